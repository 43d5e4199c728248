# A hyperparameter search (`marsloc tune`) as a Kubernetes indexed job:
# each of the 8 completions trains its contiguous share of the grid's runs
# into /work/search/runs/NNN-rR on a shared volume (marsloc reads
# JOB_COMPLETION_INDEX; --shards gives the count, which Kubernetes does not
# export). A retried index resumes its unfinished runs from their
# checkpoints. /work holds grid.toml and the base config it names. When the
# job has completed, write results.csv, results.md and the box plots:
#
#   kubectl apply -f examples/kubernetes/tune-job.yaml
#   kubectl wait --for=condition=complete job/marsloc-tune --timeout=24h
#   marsloc tune --merge --grid /work/grid.toml -o /work/search   # in a pod that mounts the volume
#
# Every index must run the same grid. Training is bit-reproducible for one
# config, seed and thread count, so keep --threads the same across indexes.
# The image and the volume claim are yours to name.
apiVersion: batch/v1
kind: Job
metadata:
  name: marsloc-tune
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimit: 8
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: tune
          image: marsloc:latest
          command:
            - marsloc
            - --threads=2
            - tune
            - --grid=/work/grid.toml
            - --shards=8
            - -o
            - /work/search
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
          volumeMounts:
            - { name: work, mountPath: /work }
      volumes:
        - name: work
          persistentVolumeClaim: { claimName: marsloc-work }

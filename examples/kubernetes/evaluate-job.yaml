# A Monte Carlo evaluation as a Kubernetes indexed job: each of the 8
# completions localizes its share of the cases (marsloc reads
# JOB_COMPLETION_INDEX; --shards gives the count, which Kubernetes does
# not export) into /results/evaluation-part-I-of-8.json on a shared
# volume. When the job has completed, merge the parts:
#
#   kubectl apply -f examples/kubernetes/evaluate-job.yaml
#   kubectl wait --for=condition=complete job/marsloc-evaluate --timeout=2h
#   marsloc evaluate --merge -o /results   # in a pod that mounts the volume
#
# The image and the volume claims are yours to name.
apiVersion: batch/v1
kind: Job
metadata:
  name: marsloc-evaluate
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: evaluate
          image: marsloc:latest
          command:
            - marsloc
            - --threads=2
            - evaluate
            - --dem=/data/gale_hirise_1m.tif
            - --methods=dense,census,ncc
            - --count=1000
            - --seed=7
            - --shards=8
            - -o
            - /results
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - { name: data, mountPath: /data, readOnly: true }
            - { name: results, mountPath: /results }
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: marsloc-dems }
        - name: results
          persistentVolumeClaim: { claimName: marsloc-results }

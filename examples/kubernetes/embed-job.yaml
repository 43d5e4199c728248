# The dense matcher's descriptor cache of a full-size orbital DTM as a
# Kubernetes indexed job: each of the 4 completions computes its share of
# the rows of 64-cell tiles (marsloc reads JOB_COMPLETION_INDEX; --shards
# gives the count, which Kubernetes does not export) into
# /caches/dtm.desc.part-I-of-4 on a shared volume. A retried index
# rebuilds its part from the start (parts are written to a temporary file
# and renamed, so a killed pod leaves none). When the job has completed,
# join the parts into the file one unsharded run writes, byte for byte:
#
#   kubectl apply -f examples/kubernetes/embed-job.yaml
#   kubectl wait --for=condition=complete job/marsloc-embed --timeout=2h
#   marsloc embed --merge -o /caches/dtm.desc   # in a pod that mounts the volume
#
# Every index must run the same command: the merge refuses parts of
# different builds. The image and the volume claims are yours to name.
apiVersion: batch/v1
kind: Job
metadata:
  name: marsloc-embed
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 4
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: embed
          image: marsloc:latest
          command:
            - marsloc
            - --threads=2
            - embed
            - --dem=/data/dtm.tif
            - --model=/models/dense
            - --precision=i8
            - --shards=4
            - -o
            - /caches/dtm.desc
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - { name: data, mountPath: /data, readOnly: true }
            - { name: models, mountPath: /models, readOnly: true }
            - { name: caches, mountPath: /caches }
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: marsloc-dems }
        - name: models
          persistentVolumeClaim: { claimName: marsloc-models }
        - name: caches
          persistentVolumeClaim: { claimName: marsloc-caches }

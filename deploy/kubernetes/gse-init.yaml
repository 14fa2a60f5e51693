# A sharded `gse init` on Kubernetes: an Indexed Job runs N shards, each with its
# JOB_COMPLETION_INDEX, then a second Job joins the parts.
#
# What must be shared: the checkpoint and the output folder, on a volume every pod
# mounts at the same path (here the PersistentVolumeClaim `models`, ReadWriteMany).
# Nothing else: the shards do not talk to each other, and `gse join` checks that the
# parts are exactly the N shards of one plan of this checkpoint.
#
#   kubectl apply -f gse-init.yaml            # the shards
#   kubectl wait --for=condition=complete job/gse-init-shards --timeout=24h
#   kubectl apply -f gse-init.yaml -l step=join   (or: kubectl create -f, the Job below)
#
# Set N in both `completions`/`parallelism` and `--part env/N`; pass the same init
# flags to every shard (the plan digest differs otherwise, and join refuses).
apiVersion: batch/v1
kind: Job
metadata:
  name: gse-init-shards
  labels: {app: gse, step: shards}
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 4
  template:
    metadata:
      labels: {app: gse, step: shards}
    spec:
      restartPolicy: OnFailure
      containers:
        - name: gse
          image: registry.example.com/gse:0.1.0   # an image with the gse binary on PATH
          command: ["gse", "--no-progress", "init", "/models/Qwen3-VL-4B-Instruct",
                    "--out", "/models/gse-parts/part-$(JOB_COMPLETION_INDEX)",
                    "--part", "env/4", "--force"]
          resources:
            requests: {cpu: "8", memory: 4Gi}
          volumeMounts:
            - {name: models, mountPath: /models}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: models}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: gse-init-join
  labels: {app: gse, step: join}
spec:
  backoffLimit: 2
  template:
    metadata:
      labels: {app: gse, step: join}
    spec:
      restartPolicy: OnFailure
      containers:
        - name: gse
          image: registry.example.com/gse:0.1.0
          command: ["sh", "-c", "gse --no-progress join /models/gse-parts/part-* --out /models/Qwen3-VL-4B-gse && gse verify /models/Qwen3-VL-4B-gse --original /models/Qwen3-VL-4B-Instruct"]
          resources:
            requests: {cpu: "2", memory: 2Gi}
          volumeMounts:
            - {name: models, mountPath: /models}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: models}

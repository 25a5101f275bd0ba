# A scipad TrainJob on the `scipad` TrainingRuntime (scipad-runtime.yaml): 4 trainer nodes with
# one GPU each. Needs in the namespace: the PVC scipad-data (the dataset at /data/kitti), the
# Secret scipad-s3 (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY); docs/DEPLOY.md shows each step.
apiVersion: v1
kind: ConfigMap
metadata:
  name: scipad-config
data:
  # The run's configuration (scipad-worker --print-config lists every key); the coordinator
  # sends it to every trainer.
  scipad.toml: |
    [run]
    name = "kitti-r18"
    [data]
    split = "eigen_zhou"
    [optim]
    batch_size = 8
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: scipad-env
data:
  # S3 settings for every scipad process; "" endpoint = AWS S3.
  AWS_REGION: us-east-1
  AWS_ENDPOINT_URL: http://seaweedfs.storage.svc:8333
  AWS_ALLOW_HTTP: "true"
---
apiVersion: trainer.kubeflow.org/v1alpha1
kind: TrainJob
metadata:
  name: scipad-kitti
spec:
  runtimeRef:
    apiGroup: trainer.kubeflow.org
    kind: TrainingRuntime
    name: scipad
  trainer:
    image: scipad:cuda
    numNodes: 4
    # One scipad-worker per node (pod); one GPU each.
    numProcPerNode: 1
    resourcesPerNode:
      requests:
        cpu: "8"
        memory: 32Gi
      limits:
        memory: 32Gi
        nvidia.com/gpu: 1
    env:
      - name: RUST_LOG
        value: info

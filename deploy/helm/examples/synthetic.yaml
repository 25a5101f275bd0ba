# A first run on the synthetic dataset of deploy/kubernetes/dataset-synthetic.yaml: two
# trainers with one GPU each, 3000 steps, a checkpoint every 500, each one evaluated.
# with the in-cluster SeaweedFS of deploy/kubernetes/seaweedfs.yaml and its Secret scipad-s3:
#   helm install scipad deploy/helm/scipad -n scipad -f deploy/helm/examples/synthetic.yaml \
#     --set image.repository=REGISTRY/scipad
run:
  name: synth-r18
  maxSteps: 3000
  config: |
    [run]
    checkpoint_every = 500
    [data]
    split = "/data/synth/splits/synth/train_files.txt"
    # The synthetic cameras are not KITTI's: use the calibration files' intrinsics.
    intrinsics = "calibration"
    height = 192
    width = 640
    [optim]
    batch_size = 8
data:
  path: /data/synth
store:
  url: s3://scipad
  endpoint: http://seaweedfs:8333
  allowHttp: true
  credentials:
    existingSecret: scipad-s3
workers:
  count: 2
  gpus: 1
eval:
  split: synth
  kind: both
  pollInterval: 30

# scipad's Helm chart. Every key is described here; values.schema.json rejects unknown keys.
# deploy/manifests/ holds this chart rendered with these defaults (tests/deploy/render.sh).

image:
  # Where you pushed the images of deploy/docker/Dockerfile (targets `cuda` and `cpu`).
  repository: scipad
  # Trainers (CUDA runtime libraries, Vulkan loader).
  cudaTag: cuda
  # Coordinator, evaluation service, decode sidecars (Debian slim).
  cpuTag: cpu
  pullPolicy: IfNotPresent
imagePullSecrets: []

# The run: the coordinator owns its configuration and sends it to every trainer.
run:
  # run.name: the folder under <store>/runs/.
  name: scipad
  # run.max_steps; 0 = every epoch of the configuration.
  maxSteps: 0
  # run.resume for the coordinator: auto resumes from the newest valid checkpoint when there
  # is one, so a coordinator that Kubernetes restarts continues the run.
  resume: auto
  # The training configuration (TOML, same keys as `scipad-worker --print-config`), mounted
  # as /etc/scipad/scipad.toml. optim.batch_size is per trainer.
  config: |
    [data]
    # Monodepth2's split file, copied into the dataset's splits/ folder.
    split = "/data/kitti/splits/eigen_zhou/train_files.txt"
  # Extra `--set KEY=VALUE` overrides for the coordinator, applied after the file.
  set: []

# The dataset every pod reads (trainers, decoders, the evaluation service).
data:
  # --data: a folder under mountPath, or s3://bucket/prefix (read with the store's credentials).
  path: /data/kitti
  mountPath: /data
  # A volume source for the dataset (any Kubernetes volume source); {} = no volume (s3:// data).
  volume:
    persistentVolumeClaim:
      claimName: scipad-data
      readOnly: true

# The checkpoint store (scipad-store): checkpoints, the coordinator's report, evaluation results.
store:
  # --store for every pod.
  url: s3://scipad
  # AWS_ENDPOINT_URL for S3-compatible servers (SeaweedFS, MinIO, Ceph); "" = AWS S3.
  endpoint: ""
  # AWS_REGION.
  region: us-east-1
  # AWS_ALLOW_HTTP: allow an http:// endpoint.
  allowHttp: false
  credentials:
    # An existing Secret with AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (and optionally
    # AWS_SESSION_TOKEN); "" = the chart creates one from the two keys below.
    existingSecret: ""
    accessKeyId: ""
    secretAccessKey: ""

# Who may call the coordinator and the trainers' all-reduce service: every RPC carries a
# shared token, read from a Secret mounted as a file (/etc/scipad-auth/token, mode 0400; the
# pods stay in ContainerCreating until the Secret exists). Create it before installing:
#   kubectl create secret generic scipad-auth --from-literal=token="$(openssl rand -hex 32)"
auth:
  # The Secret holding the token under the key `token`.
  tokenSecret: scipad-auth

coordinator:
  # The gRPC port (scipad-coord --listen 0.0.0.0:PORT) behind the coordinator's Service.
  port: 29400
  # Seconds without a worker heartbeat before the worker counts as lost.
  heartbeatTimeout: 30
  # A lost worker's share moves to the survivors while at least this many are left (the
  # global batch and learning rate stay); equal to workers.count: any loss ends the run.
  minWorkers: 1
  # Seconds to wait for every trainer to join (queues and image pulls take time).
  joinTimeout: 3600
  # HTTP/2 connections per ring link (scipad-coord --ring-stripes): more use more cores per
  # trainer for the all-reduce; 1 unless measured faster on your nodes (BENCHMARKS.md).
  ringStripes: 1
  resources:
    requests: {cpu: "2", memory: 8Gi}
    limits: {memory: 8Gi}
  nodeSelector: {}
  tolerations: []
  affinity: {}

workers:
  # Trainers in the run (the Indexed Job's completions and parallelism; the coordinator's --workers).
  count: 2
  # --backend: cuda (NVIDIA), wgpu (Vulkan), flex or ndarray (CPU).
  backend: cuda
  # nvidia.com/gpu per trainer (one trainer process per GPU; 0 for CPU backends).
  gpus: 1
  # The all-reduce port each trainer listens on and advertises (its pod IP).
  port: 29401
  # Seconds a trainer keeps retrying an unreachable coordinator or peer.
  connectTimeout: 600
  # Seconds a world's first all-reduce waits for the slowest trainer's first step, in which a
  # trainer with a cold kernel cache tunes and compiles its GPU kernels (over 9 minutes for
  # SCIPaD at 192x640: docs/OPERATIONS.md). Later all-reduces wait 120 s.
  firstAllreduceTimeout: 3600
  # Pod retries of the Job. A lost trainer does not stop the run: the others re-form without
  # it, and the retried pod joins at the next checkpoint step (docs/FAULT_TOLERANCE.md).
  backoffLimit: 3
  resources:
    requests: {cpu: "8", memory: 32Gi}
    limits: {memory: 32Gi}
  nodeSelector: {}
  tolerations:
    - key: nvidia.com/gpu
      operator: Exists
      effect: NoSchedule
  affinity: {}
  # /dev/shm: an in-memory emptyDir shared by the trainer and its decoders (decoded frames
  # travel through it; counts against the pod's memory).
  shmSize: 8Gi
  # CubeCL's on-disk cache of autotune results and compiled kernels (cuda and wgpu). A fresh
  # trainer tunes and compiles every kernel of the model before its first step (over 9 min
  # on an H200 at the minimal level: BENCHMARKS.md); with the cache on the node, a retried or
  # replacement pod there starts warm. Mounted at /var/cache/scipad (XDG_CACHE_HOME).
  kernelCache:
    # A node folder shared by the trainers on that node, writable by uid 10001 (the image's
    # user; CubeCL falls back to recompiling when it is not); "" = an emptyDir (survives
    # container restarts, not a new pod).
    hostPath: ""
    # CUBECL_AUTOTUNE_LEVEL: minimal tunes fewest candidates; balanced is CubeCL's default.
    autotuneLevel: minimal

# Decode workers (scipad-decode, iceoryx2 shared memory) beside each trainer.
decoders:
  # Decoders per trainer; 0 = the trainer decodes in-process.
  count: 0
  # false: the trainer starts its decoders inside its own container (`scipad-worker
  # --decoders K`). true: one `scipad-decode` container per decoder in the same pod, sharing
  # /dev/shm and iceoryx2's runtime folder (/tmp/iceoryx2) with the trainer, which attaches
  # to them (`--decoders K --decoder-service POOL`).
  sidecar: false
  # Sidecar only: the shared-memory pool name and the DecodeConfig JSON the sidecars decode
  # with (must match the run's configuration: `scipad-worker --print-decode-config` writes it).
  pool: scipad
  decodeConfig: ""
  resources:
    requests: {cpu: "2", memory: 4Gi}
    limits: {memory: 4Gi}

# The evaluation service: scipad-eval watch scores every new checkpoint once and writes
# eval/results.json, report.html and report.md beside it in the store.
eval:
  enabled: true
  # Split name: <data.path>/splits/NAME/test_files.txt.
  split: eigen
  # depth, odom or both.
  kind: depth
  # flex (CPU) or cuda (set gpus: 1).
  backend: flex
  gpus: 0
  pollInterval: 60
  report: true
  # Best-N retention by an evaluation metric (0 = off), e.g. keepBest: 3, metric: eigen/abs_rel.
  keepBest: 0
  metric: eigen/abs_rel
  resources:
    requests: {cpu: "4", memory: 16Gi}
    limits: {memory: 16Gi}
  nodeSelector: {}
  tolerations: []
  affinity: {}

# Who schedules the pods: default (kube-scheduler), volcano (gang-scheduled PodGroup of the
# coordinator and every trainer) or kueue (the trainers' Job queued in a LocalQueue).
scheduler:
  name: default
  volcano:
    queue: default
    # Also create the (cluster-scoped) Volcano Queue named above.
    createQueue: false
    queueWeight: 1
    priorityClassName: ""
  kueue:
    queueName: user-queue
    priorityClass: ""

# Extra environment for every scipad container, e.g. RUST_LOG.
env:
  - name: RUST_LOG
    value: info
podSecurityContext:
  runAsNonRoot: true
  runAsUser: 10001
  fsGroup: 10001

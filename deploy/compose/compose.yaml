# scipad on one GPU host: an S3-compatible server (SeaweedFS), the coordinator, one trainer on
# the GPU and the evaluation service, all built from this repository (deploy/docker/Dockerfile).
#
#   docker compose -p scipad -f deploy/compose/compose.yaml up --build
#
# The dataset is the synthetic KITTI-layout set rendered by the `data` service into the
# `dataset` volume; for real KITTI set SCIPAD_DATA=/abs/path/to/kitti_root (mounted at /data),
# SCIPAD_DATA_PATH=/data and the split variables below. Checkpoints, the coordinator's report
# and the evaluation reports land in the bucket `scipad`; the SeaweedFS filer shows them at
# http://127.0.0.1:8888/buckets/scipad/runs/ (see docs/DEPLOY.md).
x-s3-env: &s3-env
  # The server creates this identity from the same two variables; change both in .env.
  AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:-scipad}
  AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:-scipad-local-secret}
  AWS_ENDPOINT_URL: http://seaweedfs:8333
  AWS_REGION: us-east-1
  AWS_ALLOW_HTTP: "true"
  RUST_LOG: ${RUST_LOG:-info}

x-cpu-image: &cpu-image
  build:
    context: ../..
    dockerfile: deploy/docker/Dockerfile
    target: cpu
  image: scipad:cpu

services:
  seaweedfs:
    build:
      context: ../..
      dockerfile: deploy/docker/Dockerfile
      target: seaweedfs
    image: scipad-seaweedfs:4.48
    command:
      - mini
      - -dir=/home/weed/data
      - -ip=seaweedfs
      - -ip.bind=0.0.0.0
      - -bucket=scipad
      - -admin.ui=false
      - -webdav=false
      - -s3.port.iceberg=0
      - -s3.port.lance=0
    environment:
      AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:-scipad}
      AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:-scipad-local-secret}
    ports:
      - 127.0.0.1:8333:8333   # S3
      - 127.0.0.1:8888:8888   # filer (browse the bucket)
    volumes:
      - s3-data:/home/weed/data
    healthcheck:
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', 8333), 2)"]
      interval: 2s
      retries: 30

  data:
    <<: *cpu-image
    entrypoint: [scipad]
    command: [synth, --out, /data/synth, --preset, small, --drives, "3", --frames, "60"]
    # Always its own volume, so a KITTI folder given as SCIPAD_DATA is never written to.
    volumes:
      - dataset:/data

  # The run's token (every RPC between the coordinator and the trainer carries it): 32
  # random bytes written once into the `auth` volume, owned by the services' user, mode 0600.
  token:
    <<: *cpu-image
    user: "0"
    entrypoint: [sh, -c]
    command:
      - "[ -s /auth/token ] || (umask 077; od -An -N32 -tx1 /dev/urandom | tr -d ' \\n' > /auth/token); chown 10001 /auth/token; chmod 600 /auth/token"
    volumes:
      - auth:/auth

  coord:
    <<: *cpu-image
    entrypoint: [scipad-coord]
    command:
      - --workers=1
      - --listen=0.0.0.0:29400
      - --auth-token-file=/auth/token
      - --data=${SCIPAD_DATA_PATH:-/data/synth}
      - --store=s3://scipad
      - --max-steps=${SCIPAD_MAX_STEPS:-2000}
      - --set=run.name="${SCIPAD_RUN:-demo}"
      - --set=run.resume="auto"
      - --set=run.checkpoint_every=${SCIPAD_CHECKPOINT_EVERY:-500}
      - --set=data.split="${SCIPAD_TRAIN_SPLIT:-/data/synth/splits/synth/train_files.txt}"
      - --set=data.intrinsics="${SCIPAD_INTRINSICS:-calibration}"
      - --set=data.height=${SCIPAD_HEIGHT:-96}
      - --set=data.width=${SCIPAD_WIDTH:-320}
    environment: *s3-env
    volumes:
      - ${SCIPAD_DATA:-dataset}:/data:ro
      - auth:/auth:ro
    depends_on:
      seaweedfs:
        condition: service_healthy
      data:
        condition: service_completed_successfully
      token:
        condition: service_completed_successfully

  worker:
    build:
      context: ../..
      dockerfile: deploy/docker/Dockerfile
      target: cuda
    image: scipad:cuda
    entrypoint: [scipad-worker]
    command:
      - --coord=coord:29400
      - --listen=0.0.0.0:29401
      - --auth-token-file=/auth/token
      - --backend=${SCIPAD_BACKEND:-cuda}
      - --data=${SCIPAD_DATA_PATH:-/data/synth}
      - --store=s3://scipad
      - --connect-timeout=300
      - --no-progress
    environment: *s3-env
    # Decoded frames travel through shared memory (Docker's default /dev/shm is 64 MiB).
    shm_size: 8gb
    volumes:
      - ${SCIPAD_DATA:-dataset}:/data:ro
      - auth:/auth:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on:
      - coord

  eval:
    <<: *cpu-image
    entrypoint: [scipad-eval]
    command:
      - watch
      - --store=s3://scipad
      - --run=${SCIPAD_RUN:-demo}
      - --data=${SCIPAD_DATA_PATH:-/data/synth}
      - --split=${SCIPAD_EVAL_SPLIT:-synth}
      - --kind=${SCIPAD_EVAL_KIND:-both}
      - --backend=flex
      - --poll-interval=15
      - --report
    environment: *s3-env
    volumes:
      - ${SCIPAD_DATA:-dataset}:/data:ro
    depends_on:
      seaweedfs:
        condition: service_healthy
      data:
        condition: service_completed_successfully

volumes:
  s3-data:
  dataset:
  auth:

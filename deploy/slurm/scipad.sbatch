#!/usr/bin/env bash
# scipad on Slurm: the coordinator on the batch host, one trainer per GPU through srun, then
# the evaluation report of every checkpoint.
#
#   SCIPAD_BIN=/shared/scipad/bin SCIPAD_DATA=/shared/kitti SCIPAD_STORE=s3://bucket/scipad \
#     sbatch deploy/slurm/scipad.sbatch
#
# No wrapper runs inside the tasks: scipad-worker reads its rank and the run's size from
# SLURM_PROCID / SLURM_NTASKS and the coordinator's address from SLURM_LAUNCH_NODE_IPADDR (the
# host srun was started from, i.e. this script's) with MASTER_PORT.
#SBATCH --job-name=scipad
#SBATCH --nodes=2
#SBATCH --ntasks=8
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --time=48:00:00
#SBATCH --output=scipad-%j.out
set -euo pipefail

bin=${SCIPAD_BIN:?folder holding scipad-coord, scipad-worker and scipad-eval}
data=${SCIPAD_DATA:?the dataset root (KITTI Raw with its splits/ folder), the same path on every node}
store=${SCIPAD_STORE:?checkpoint store: s3://bucket/prefix (AWS_* variables) or a shared folder}
run=${SCIPAD_RUN:-kitti-r18}
split=${SCIPAD_TRAIN_SPLIT:-$data/splits/eigen_zhou/train_files.txt}
export MASTER_PORT=${MASTER_PORT:-29400}
# The run's token (every RPC carries it), on storage every node sees; made once, mode 0600.
export SCIPAD_AUTH_TOKEN_FILE=${SCIPAD_AUTH_TOKEN_FILE:-$HOME/.scipad/auth-token}
if [[ ! -s $SCIPAD_AUTH_TOKEN_FILE ]]; then
  mkdir -p "$(dirname "$SCIPAD_AUTH_TOKEN_FILE")"
  (umask 077 && openssl rand -hex 32 >"$SCIPAD_AUTH_TOKEN_FILE")
fi

# The coordinator takes --workers from SLURM_NTASKS; it listens on all interfaces (the
# trainers are on other nodes), and the token file comes from SCIPAD_AUTH_TOKEN_FILE.
# run.resume=auto: resubmitting the script continues from the newest checkpoint.
"$bin/scipad-coord" --listen "0.0.0.0:$MASTER_PORT" --data "$data" --store "$store" \
  ${SCIPAD_CONFIG:+--config "$SCIPAD_CONFIG"} \
  --set "run.name=\"$run\"" --set 'run.resume="auto"' --set "data.split=\"$split\"" \
  --log-format json &
coord=$!
trap 'kill "$coord" 2>/dev/null || true' EXIT

# One task per GPU (CUDA_VISIBLE_DEVICES is set per task); one failure ends the step.
srun --kill-on-bad-exit=1 "$bin/scipad-worker" --listen 0.0.0.0:0 --backend "${SCIPAD_BACKEND:-cuda}" \
  --data "$data" --store "$store" --no-progress --log-format json
wait "$coord"
trap - EXIT

# Score every checkpoint once on one GPU and write report.html / report.md beside each in
# the store (a one-task step: scipad-eval looks for no coordinator).
srun --ntasks=1 --nodes=1 "$bin/scipad-eval" watch --store "$store" --run "$run" --data "$data" \
  --split "${SCIPAD_EVAL_SPLIT:-eigen}" --kind depth --backend "${SCIPAD_BACKEND:-cuda}" --once --report

#!/usr/bin/env bash
# Every GPU benchmark, on the GPU machine, from prebuilt binaries (no Rust toolchain there).
#
# Build here (scripts/install-llvm-for-cuda.sh once):
#   CARGO_TARGET_DIR=~/.cache/scipad/target-cuda cargo bench --no-run -p scipad-train -p scipad-dist \
#     -p scipad-decode --features scipad-train/cuda,scipad-dist/cuda   (+ scipad-*/wgpu for wgpu)
#   CARGO_TARGET_DIR=~/.cache/scipad/target-cuda cargo build --release -p scipad-decode
#   (about 45 min cold on the 2-core VM), then `bash scripts/pack-device-bins.sh`, which strips
#   the bench binaries of target-cuda/release/deps and xz's them into .device-bin-*/ (git-ignored).
# Or, for the eval, learn and worker modes, everything in one build (30 min cold on the 2-core VM, session 16):
#   CARGO_TARGET_DIR=~/.cache/scipad/target-cuda cargo build --release -p scipad -p scipad-train \
#     -p scipad-dist --bench learning --bench backend_agreement --bench step_profile --bench train_step \
#     --bin scipad-worker --bin scipad --features scipad/cuda,scipad-train/cuda,scipad-dist/cuda
# Vulkan loader for wgpu: .gl/*.deb (see the device notes); carried with .device-bin.
#
#   benches/gpu.sh check|fast|agree|agreeframework|more|learn|learnset|learn16|warm|profile|eval|worker|evalspeed|allreduce OUT_DIR
#
# check: CUDA (and wgpu) against ndarray; the training step at 192x640 b8, f32 and bf16;
#        the PyTorch reference at the same settings (eager, TF32 on and off).
# fast:  the step profile, the step at every size, agreement, PyTorch eager b8.
# more:  batch 12 and 320x1024; torch.compile.
# agreeframework: the multi-frame framework's step on CUDA against ndarray (carry backend_agreement).
# learn: the learning benchmark at 192x640, f32: SCIPaD PoseNet + DepthNet, SCIPaD PoseNet in
#        SCIPaD's multi-frame framework (student and teacher scored), baseline PoseNet.
# learnset: scipad, baseline and manydepth learning runs at once, resumable across calls
#        (LEARN_RUNS, LEARN_STATE, LEARN_STEPS); manydepth-notriplet, manydepth-noautomask and
#        manydepth-md are the framework without the triplet loss, without auto-masking and
#        with ManyDepth's own objective; scipad-noautomask the single DepthNet without it;
#        manydepth-smooth the framework with Monodepth2's smoothness term, scipad-nosmooth the
#        single DepthNet without it.
# learn16: SCIPaD PoseNet + DepthNet in bf16, and with the unfrozen flow backbone.
#        LEARN_EVAL_BACKEND=flex scores a CPU copy of the weights (CUDA inference returned
#        negative depths in session 13); LEARN_STEPS, LEARN_EVAL_EVERY, LEARN_TIMEOUT.
# warm:  only the headline step (SCIPaD, 192x640 b8 f32), given the whole budget: CubeCL's
#        first step JIT-compiles and autotunes every kernel of the model (minutes).
#        CUBECL_AUTOTUNE_LEVEL=minimal|balanced|extensive picks the tuning effort.
# profile: only the step profile (where the time goes), given the whole budget;
#        PROFILE_ONLY=pose_scipad_caffe times CAFFE's two affinity formulations alone.
# worker: scipad-worker itself on cuda with its decode processes (shared memory): the
#        trainer's wait for data per step (issue 7); DECODERS="auto 1" runs each count,
#        WORKER_STEPS; WORKER_SET=KEY=VALUE one more setting, e.g.
#        WORKER_SET='optim.non_finite_gradients="apply"' times the step without the gradient
#        check. Needs the scipad-worker and scipad binaries (synth). Pack `scipad`
#        from a CPU-only release build (it only renders the set: 7.3 MB xz, against 33.6 MB
#        with CUDA, which with scipad-worker's 35.1 MB is over one call's 64 MiB):
#          CARGO_TARGET_DIR=~/.cache/scipad/target-rel cargo build --release -p scipad --bin scipad
#          bash scripts/pack-device-bins.sh .device-bin-worker=scipad-worker
#          CARGO_TARGET_DIR=~/.cache/scipad/target-rel bash scripts/pack-device-bins.sh .device-bin-worker=scipad
# eval:  CUDA inference (the validation model) against ndarray stage by stage, then the
#        agreement of the whole training step (EVAL_TRAIN=0 skips it).
# evalspeed: `scipad-eval checkpoint --backend cuda` end to end (frames read, decoded and
#        resized, depth forward passes, Velodyne ground truth, metrics; issue 12) on the worker
#        set's test drive (KITTI size), for a random-init full-size checkpoint made by one
#        flex step; EVAL_BATCHES="1 8". Carry scipad-eval (CUDA), and scipad-worker and scipad
#        from the CPU-only build (they only make the checkpoint and render the set):
#          bash scripts/pack-device-bins.sh .device-bin-evalspeed=scipad-eval
#          CARGO_TARGET_DIR=~/.cache/scipad/target-rel bash scripts/pack-device-bins.sh \
#            .device-bin-evalspeed=scipad-worker,scipad
# CubeCL's on-disk cache (autotune results, compiled kernels; the `persistence` feature) is
# written to OUT_DIR/cubecl-env.tgz.NN (15 MiB pieces: the device returns files of 16 MiB at
# most); carry the pieces back in .cubecl-env/ and the next run starts warm. Commit the newest
# pieces to benches/kernel-cache/ before the session ends (the VM and .cubecl-env/ may not
# survive it): a fresh clone then starts from them.
# Results: OUT_DIR/results.tgz (one JSON and one log per run) and OUT_DIR/summary.txt.
set -u
mode=${1:?check|fast|agree|agreeframework|more|learn|learnset|learn16|warm|profile|eval|worker|evalspeed|allreduce}
out=${2:?OUT_DIR}
work=/tmp/scipad-gpu
bin=/tmp/scipad-bin
mkdir -p "$out" "$work" "$bin"
here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"
for b in train_step learning backend_agreement step_profile shm_transport allreduce scipad-decode scipad-worker scipad-eval scipad; do
  # carried per mode (the 64 MiB limit): .device-bin/ or .device-bin-<mode>/
  src=$(ls .device-bin*/$b.xz 2>/dev/null | head -1)
  [ -n "$src" ] || continue
  [ -x $bin/$b ] || { xz -dc "$src" > $bin/$b && chmod +x $bin/$b; }
done
if ls .gl/*.deb >/dev/null 2>&1; then
  for f in .gl/*.deb; do dpkg -x "$f" /; done
  ldconfig
fi
export VK_DRIVER_FILES=${VK_DRIVER_FILES:-/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json}
# CubeCL's cache under the repo's target/environment, and its autotune log in the results.
# The carried .cubecl-env/ wins over the committed benches/kernel-cache/ (the last cache
# a session brought back from a GPU, so a fresh clone does not start cold). On a machine
# kept warm between calls, target/environment is already there and grows.
for cache in .cubecl-env benches/kernel-cache; do
  if [ ! -d target/environment ] && ls $cache/cubecl-env.tgz* >/dev/null 2>&1; then
    mkdir -p target && cat $cache/cubecl-env.tgz* | tar xz -C target && echo "kernel cache from $cache"
  fi
done
[ -f cubecl.toml ] || printf '[autotune.logger]\nlevel = "minimal"\nfile = "%s/autotune.log"\n' "$work" > cubecl.toml
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$work/gpu.txt"
summary=$work/summary.txt

start=$(date +%s)
budget=${BUDGET_S:-540} # the whole mode ends inside the device's 10-minute command limit

# run NAME TIMEOUT CMD...: one benchmark, its JSON and log kept, the last line summarised;
# skipped when the mode's budget is nearly spent.
run() {
  local name=$1 limit=$2
  shift 2
  local left=$(( budget - ($(date +%s) - start) ))
  [ $left -lt $limit ] && limit=$left
  if [ $limit -lt 20 ]; then echo "$name skipped (budget spent)" | tee -a "$summary"; return; fi
  local t0=$(date +%s)
  timeout "$limit" "$@" > "$work/$name.json.tmp" 2> "$work/$name.log"
  local rc=$?
  grep '^{' "$work/$name.json.tmp" | tail -1 > "$work/$name.json"
  rm -f "$work/$name.json.tmp"
  echo "$name rc=$rc $(( $(date +%s) - t0 ))s $(cut -c1-400 "$work/$name.json")" | tee -a "$summary"
  [ $rc = 0 ] || tail -5 "$work/$name.log" | sed 's/^/    /' | tee -a "$summary"
}
step() { # NAME POSE H W B PRECISION [backend]
  run "step-$1" ${STEP_LIMIT:-150} $bin/train_step --backend "${7:-cuda}" --pose "$2" --height "$3" --width "$4" \
    --batch "$5" --precision "$6" --warmup ${WARMUP:-3} --steps ${STEPS:-10}
}
torch() { # NAME ARGS...
  local name=$1
  shift
  run "torch-$name" 150 python3 benches/python/train_step.py --device cuda --json "$work/torch-$name.full.json" "$@"
}

# The learning modes' shared arguments for STEPS steps: full-size networks at 192x640,
# batch 8, on cuda, the synthetic set of 4 drives x 60 frames.
learn_args() {
  echo "--backend cuda --size full --height 192 --width 640 --batch 8 --steps $1 --eval-every ${LEARN_EVAL_EVERY:-100} --drives 4 --frames 60 --eval-backend ${LEARN_EVAL_BACKEND:-cuda}"
}

# The worker mode's KITTI-size synthetic set (minutes to render): rendered aside and moved
# into place when whole, so a call cut off mid-render leaves no half set behind.
worker_set() {
  [ -x $bin/scipad ] || { echo "no scipad binary: no synthetic set" | tee -a "$summary"; return; }
  rm -rf "$work/synth.partial"
  timeout $budget $bin/scipad synth --out "$work/synth.partial" --preset kitti --drives ${WORKER_DRIVES:-4} \
    --frames ${WORKER_FRAMES:-100} > "$work/synth.log" 2>&1 && mv "$work/synth.partial" "$work/synth" \
    || tail -3 "$work/synth.log"
}

case $mode in
  check)
    agree="--reference ndarray --height 96 --width 320 --batch 2"
    run agree-cuda-scipad 150 $bin/backend_agreement --backend cuda --pose scipad $agree
    run agree-cuda-scipad-continuous 150 $bin/backend_agreement --backend cuda --pose scipad $agree \
      --set loss.automask=false --set loss.avg_reprojection=true
    run agree-cuda-baseline 150 $bin/backend_agreement --backend cuda --pose baseline $agree
    run agree-wgpu-scipad 150 $bin/backend_agreement --backend wgpu --pose scipad $agree
    step scipad-192x640-b8-f32 scipad 192 640 8 f32
    step scipad-192x640-b8-bf16 scipad 192 640 8 bf16
    step baseline-192x640-b8-f32 baseline 192 640 8 f32
    step baseline-192x640-b8-bf16 baseline 192 640 8 bf16
    torch scipad-192x640-b8-eager-tf32on --pose scipad --height 192 --width 640 --batch 8 --tf32 on
    torch scipad-192x640-b8-eager-tf32off --pose scipad --height 192 --width 640 --batch 8 --tf32 off
    torch baseline-192x640-b8-eager-tf32on --pose baseline --height 192 --width 640 --batch 8 --tf32 on
    torch scipad-192x640-b8-eager-bf16conv --pose scipad --height 192 --width 640 --batch 8 --tf32 on --dtype bf16-conv
    ;;
  fast)
    # After turning on autotune + fusion: the headline step and PyTorch eager on this same
    # machine first, then where the step's time goes, then the other sizes.
    step scipad-192x640-b8-f32 scipad 192 640 8 f32
    torch scipad-192x640-b8-eager-tf32on --pose scipad --height 192 --width 640 --batch 8 --tf32 on
    run profile-scipad-192x640-b8 200 $bin/step_profile --backend cuda --pose scipad --height 192 --width 640 \
      --batch 8 --warmup 1 --reps 3 --json "$work/profile.full.json"
    step scipad-192x640-b8-bf16 scipad 192 640 8 bf16
    step baseline-192x640-b8-f32 baseline 192 640 8 f32
    step scipad-192x640-b12-f32 scipad 192 640 12 f32
    step scipad-320x1024-b8-f32 scipad 320 1024 8 f32
    ;;
  agree)
    # The decode transport, then agreement with ndarray (the autotuned build).
    # Decode workers' shared-memory transport and decode rate on this machine's idle cores.
    [ -x $bin/shm_transport ] && SCIPAD_DECODE_BIN=$bin/scipad-decode timeout 150 $bin/shm_transport \
      > "$out/shm-transport.txt" 2>&1; echo "shm-transport rc=$?" | tee -a "$summary"
    agree="--reference ndarray --height 96 --width 320 --batch 2"
    run agree-cuda-scipad 190 $bin/backend_agreement --backend cuda --pose scipad $agree
    run agree-cuda-baseline 190 $bin/backend_agreement --backend cuda --pose baseline $agree
    ;;
  agreeframework)
    # SCIPaD's multi-frame framework on CUDA against ndarray (issue 14): on CUDA at 192x640 it
    # diverged with the student's reprojection mask empty, on flex it did not (session 21).
    # The framework's parts, terms, multi-frame share and the student's and teacher's
    # gradients at AGREE_SIZE (96x320; 192x640 is the training size), full-size networks.
    # Session 22: two sizes in one call both ran out of time compiling the first training
    # step, so one size gets the budget. First the cost volume's stages from fixed inputs
    # (seconds): the grid_sample that misread a permuted grid (fixed in session 22).
    fw="--set model.depth=\"manydepth\" --set loss.preset=\"scipad_release\" --set loss.matching_augmentation=false --set loss.automask=false"
    run agree-cuda-cost-volume-stages 90 $bin/backend_agreement --cost-volume-stages --backend cuda \
      --reference ndarray
    size=${AGREE_SIZE:-96x320}
    # --no-eval: the inference rows (session 22's, known) would take minutes of the budget.
    run agree-cuda-framework-$size 600 $bin/backend_agreement --backend cuda --pose scipad \
      --reference ndarray --size full --height ${size%x*} --width ${size#*x} --batch 2 --no-eval $fw
    ;;
  more)
    step scipad-192x640-b12-f32 scipad 192 640 12 f32
    step scipad-320x1024-b8-f32 scipad 320 1024 8 f32
    step scipad-320x1024-b8-bf16 scipad 320 1024 8 bf16
    torch scipad-192x640-b12-eager-tf32on --pose scipad --height 192 --width 640 --batch 12 --tf32 on
    torch scipad-320x1024-b8-eager-tf32on --pose scipad --height 320 --width 1024 --batch 8 --tf32 on
    torch scipad-192x640-b8-eager-channelslast --pose scipad --height 192 --width 640 --batch 8 --tf32 on --channels-last
    torch scipad-192x640-b8-compile-default --pose scipad --height 192 --width 640 --batch 8 --tf32 on \
      --compile default --warmup 5 --steps 10
    torch baseline-192x640-b8-compile-default --pose baseline --height 192 --width 640 --batch 8 --tf32 on \
      --compile default --warmup 5 --steps 10
    ;;
  warm)
    STEP_LIMIT=$budget WARMUP=${WARMUP:-2} step scipad-192x640-b8-f32 scipad 192 640 8 f32
    ;;
  eval)
    # CUDA inference against ndarray, stage by stage (carry .device-bin-eval: backend_agreement
    # alone, plus the cache): the learning bench's 192x640 batch-1 probe, then 96x320 batch 2
    # with the training step's rows too.
    run eval-cuda-192x640-b1 ${EVAL_LIMIT:-200} $bin/backend_agreement --backend cuda --reference ndarray \
      --pose scipad --height 192 --width 640 --batch 1 --eval-only
    [ "${EVAL_TRAIN:-1}" = 1 ] && run agree-cuda-scipad-96x320-b2 $budget $bin/backend_agreement --backend cuda --reference ndarray \
      --pose scipad --height 96 --width 320 --batch 2
    ;;
  profile)
    # Where the warm step's time goes (carry .device-bin-prof: step_profile alone, plus the cache).
    run profile-scipad-192x640-b8 $budget $bin/step_profile --backend cuda --pose scipad --height 192 \
      --width 640 --batch 8 --warmup 1 --reps ${REPS:-3} --json "$work/profile.full.json" \
      ${PROFILE_ONLY:+--only $PROFILE_ONLY}
    ;;
  worker)
    # The product's own path (issue 7): scipad-worker on cuda, fed by DECODERS decode
    # processes (default auto: the cores less two, at most 12) through shared memory, on a
    # KITTI-size synthetic set (1242x375 PNGs) at 192x640, batch 8. Its log lines (every 10
    # steps) and its summary carry the trainer's wait for data per step.
    data=$work/synth
    [ -d "$data" ] || worker_set
    # Per-step `data_wait_ms` and `step_ms` (debug); pliron, CubeCL's IR library, would
    # log every kernel at info (4.5 GB in 4 minutes, session 17).
    export RUST_LOG=${RUST_LOG:-warn,scipad=debug}
    for k in ${DECODERS:-auto}; do
      run worker-cuda-decoders-$k $budget $bin/scipad-worker --backend cuda --data "$data" \
        --store "$work/runs-$k" --max-steps ${WORKER_STEPS:-300} --decoders $k --no-progress \
        --set data.intrinsics=calibration --set run.log_every=10 --set run.checkpoint_every=0 \
        ${WORKER_SET:+--set $WORKER_SET}
      grep -h "data_wait" "$work/worker-cuda-decoders-$k.log" | grep -v "step timing" | tail -4 | cut -c1-400 | tee -a "$summary"
    done
    ;;
  evalspeed)
    data=$work/synth
    [ -d "$data" ] || worker_set
    store=$work/evalspeed-store
    ck=$store/runs/evalspeed/checkpoints/0000000001
    [ -d "$ck" ] || run evalspeed-checkpoint 300 $bin/scipad-worker --backend flex --data "$data" \
      --max-steps 1 --store "$store" --name evalspeed --batch-size 1 --decoders 0 --no-progress \
      --set data.intrinsics=calibration --set run.checkpoint_every=0
    for b in ${EVAL_BATCHES:-1 8}; do
      run evalspeed-cuda-b$b $budget $bin/scipad-eval checkpoint --ckpt "$ck" --data "$data" \
        --split synth --kind depth --backend ${EVAL_BACKEND:-cuda} --batch-size $b --out "$work/evalspeed-out-$b" \
        --json "$work/evalspeed-cuda-b$b.full.json"
      python3 -c 'import json, sys; r = json.load(open(sys.argv[1])); t = r["timing"]; print("batch", sys.argv[2], "timing", json.dumps(t), "depth frames/s %.2f" % (t["depth_frames"] / max(1e-9, sum(t[k] for k in ("load_s", "inference_s", "ground_truth_s", "scoring_s")))), "abs_rel", r["depth"]["mean"]["abs_rel"])' \
        "$work/evalspeed-cuda-b$b.full.json" $b 2>&1 | tee -a "$summary"
    done
    ;;
  learn)
    common=$(learn_args ${LEARN_STEPS:-600})
    # SCIPaD's PoseNet and the baseline PoseNet with the single-frame DepthNet (issue 12's
    # comparison) first, then SCIPaD's PoseNet inside SCIPaD's framework (the multi-frame
    # student and its teacher, both scored), which gets what is left of the budget.
    run learn-scipad-f32 ${LEARN_TIMEOUT:-170} $bin/learning --pose scipad --precision f32 $common
    run learn-baseline-f32 ${LEARN_TIMEOUT:-170} $bin/learning --pose baseline --precision f32 $common
    run learn-scipad-manydepth-f32 ${LEARN_TIMEOUT:-170} $bin/learning --pose scipad --depth manydepth --precision f32 $common
    ;;
  allreduce)
    # The gradient all-reduce over loopback gRPC next to raw loopback TCP (issue 6) on this
    # machine's 16 cores, where the ring members do not fight over 2 (a CPU-only binary:
    # CARGO_TARGET_DIR=~/.cache/scipad/target-rel cargo bench --no-run -p scipad-dist --bench allreduce).
    # per-member: each ring member on its own 2-thread runtime, as in a scipad-worker process
    # (per-member-4: 4 threads, for the striped rows);
    # STRIPES: connections per link (scipad-coord --ring-stripes), each row per count.
    timeout ${ALLREDUCE_LIMIT:-240} $bin/allreduce --reps ${REPS:-3} --stripes ${STRIPES:-1,4} \
      --runtimes ${RUNTIMES:-shared,per-member,per-member-4} --json "$work/allreduce.json" 2>&1 | tee -a "$summary"
    lscpu | grep -m2 'Model name\|^CPU(s)' | tee -a "$summary"
    ;;
  learnset)
    # Up to three learning runs at once on the one GPU (192x640, f32), so every curve gets
    # the same machine time: LEARN_RUNS from scipad (SCIPaD PoseNet + DepthNet), baseline
    # (baseline PoseNet + DepthNet: issue 12's comparison) and manydepth (SCIPaD PoseNet in
    # SCIPaD's multi-frame framework, student and teacher scored: issue 14's). Each saves
    # its state at every evaluation under LEARN_STATE (outside OUT_DIR: ~350 MB a run), and
    # the next call on the same warm machine goes on from there, so a curve spans calls.
    # The first call renders the set (~100 s on the GPU host, session 19) once into
    # LEARN_STATE/sets, the runs that start with it waiting for that render, before their
    # curves' clocks start (`ready after N s` in their logs); later calls reuse it.
    state=${LEARN_STATE:-/tmp/scipad-learn-state}
    common="$(learn_args ${LEARN_STEPS:-3000}) --log-every 50"
    for n in ${LEARN_RUNS:-scipad baseline manydepth}; do
      # NAME-bf16 is run NAME in bf16 mixed precision (issue 4: does its curve follow f32?).
      prec=f32
      case $n in *-bf16) prec=bf16; n=${n%-bf16} ;; esac
      case $n in
        scipad) args="--pose scipad" ;;
        baseline) args="--pose baseline" ;;
        manydepth) args="--pose scipad --depth manydepth" ;;
        # The framework's parts switched off one at a time: it diverged on CUDA with all of
        # them (session 20). Without TriDepth's triplet term:
        manydepth-notriplet) args="--pose scipad --depth manydepth --set loss.triplet_weight=0 --set data.semantic_labels=false" ;;
        # Without auto-masking: on the CPU (64x192, full size) the framework learnt only so
        # (BENCHMARKS.md, session 20).
        manydepth-noautomask) args="--pose scipad --depth manydepth --set loss.automask=false" ;;
        # ... and the single DepthNet likewise, for issue 14's comparison on equal terms.
        scipad-noautomask) args="--pose scipad --set loss.automask=false" ;;
        # With ManyDepth's own objective (smoothness, mean over scales, no triplet loss):
        manydepth-md) args="--pose scipad --depth manydepth --set loss.preset=\"manydepth\" --set data.semantic_labels=false" ;;
        # Session 23: after the grid fix the framework learnt for 400 steps on CUDA, then its
        # student (or, without auto-masking, its teacher) collapsed; scipad_release drops
        # Monodepth2's smoothness term, which the stable single-DepthNet runs had. The
        # framework with it, and the single DepthNet without it:
        manydepth-smooth) args="--pose scipad --depth manydepth --set loss.smoothness_weight=0.001" ;;
        scipad-nosmooth) args="--pose scipad --set loss.smoothness_weight=0" ;;
        *) echo "LEARN_RUNS: unknown run $n" | tee -a "$summary"; continue ;;
      esac
      [ $prec = f32 ] || n=$n-$prec
      run learn-$n $budget $bin/learning $args --precision $prec --state $state/$n --sets $state/sets $common &
    done
    # With the scipad binary carried too, the worker mode's set is rendered meanwhile, on
    # the cores the runs leave idle (on a warm machine /tmp survives to the next call).
    [ -d "$work/synth" ] || [ ! -x $bin/scipad ] || { (renice -n 19 $BASHPID >/dev/null; worker_set) & }
    wait
    for n in ${LEARN_RUNS:-scipad baseline manydepth}; do
      grep -h '^{"step"\|NaN\|skipped\|resumed\|panicked' "$work/learn-$n.log" | tail -14 | cut -c1-330 | sed "s/^/$n: /" | tee -a "$summary"
      grep -h '^step ' "$work/learn-$n.log" | tail -1 | sed "s/^/$n: /" | tee -a "$summary"
    done
    ;;
  learn16)
    common=$(learn_args ${LEARN_STEPS:-600})
    run learn-scipad-bf16 ${LEARN_TIMEOUT:-250} $bin/learning --pose scipad --precision bf16 $common
    run learn-scipad-unfrozen-f32 ${LEARN_TIMEOUT:-250} $bin/learning --pose scipad --unfrozen --precision f32 $common
    ;;
esac
# Not the worker mode's synthetic set or its runs (hundreds of MB; the device returns 16 MiB files).
tar czf "$out/results.tgz" --exclude=./synth --exclude=./synth.partial --exclude='./runs-*' -C "$work" .
[ -d target/environment ] && tar cz -C target environment | split -b 15m -d - "$out/cubecl-env.tgz."
du -sh target/environment 2>/dev/null
cp "$summary" "$out/summary.txt"

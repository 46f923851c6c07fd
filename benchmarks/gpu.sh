#!/usr/bin/env bash
# The performance benchmarks a GPU changes, on CUDA, each writing benchmarks/results/<name>_cuda.json:
#   inference_overhead  wrapped vs bare predict_action_chunk, tiny and mid X-VLA, K = 0-16, batch 1 and 8, float32
#                       and bfloat16 (X-VLA's dtype option; its LeRobot default is float32); and at real size
#                       (SmolVLA at smolvla_base's shapes, X-VLA at 0.9 B's, random init), K = 0, 4, 16, batch 1
#   svd                 LoRA A's SVDs and the subspace growth on a 0.9 B X-VLA's adapted layer shapes
#   training_step       lerobot-train --policy.type=orthoskill vs --peft.method_type=LORA per step, tiny and mid
#   bookkeeping         the between-skill passes and SVDs as a share of the stage's training loop
# training_step and bookkeeping time stages on orthoskill-bench's smoke data (a few demos per skill, recorded in
# seconds) so that the whole script fits 8 minutes on one H100 from a bare machine (an estimate: no GPU has been
# lent so far; the real-size inference run adds about a minute of building its two random-init bases). The timed
# stages are 150 and 400 steps long. Not here: envs (MuJoCo runs on the CPU), footprint (bytes, the same on any
# device), scaling (several ranks), real_size (a 450 M SmolVLA per run: minutes of setup alone).
#
#   bash benchmarks/gpu.sh                          # on the GPU machine
#   bash benchmarks/gpu.sh --device=cpu --quick     # every script's smoke run on CPU (what the tests run)
#   bash benchmarks/gpu.sh --full                   # orthoskill-bench's `full` preset instead (see below)
#
# Options: --device=cuda|cpu, --quick (each script's smoke run), --out-dir=DIR (default benchmarks/results),
# --workdir=DIR (the bench cache for the stages; default outputs/orthoskill-bench-gpu), --full.
#
# --full runs `orthoskill-bench --preset=full` (the paper's four real-world skills, every method, three orderings,
# 3000-step stages, 64x64 images) on the device, 8 method chains at a time with 2 torch threads each for the
# evaluations' 16 CPU cores, its report in docs/results/full/. Expected time, estimated (not yet measured, no GPU
# lent so far): ~105 stages of 3000 steps (9 continual methods x 3 orderings x 4 skills, less the shared first
# LoRA stages; the joint run 12 000) at an assumed ~25 tiny-X-VLA steps/s per chain on one H100, 8 chains at once,
# is ~1 h of training; the ~300 evaluation cells (20 rollouts of up to 130 steps each, MuJoCo on the CPU) add
# ~1-2 h. It is resumable: rerun the same command after a stop.
set -euo pipefail
cd "$(dirname "$0")/.."

DEVICE=cuda
QUICK=()
FULL=0
OUT_DIR=benchmarks/results
WORKDIR=outputs/orthoskill-bench-gpu
for arg in "$@"; do
  case "$arg" in
    --device=*) DEVICE="${arg#*=}" ;;
    --quick) QUICK=(--quick) ;;
    --out-dir=*) OUT_DIR="${arg#*=}" ;;
    --workdir=*) WORKDIR="${arg#*=}" ;;
    --full) FULL=1 ;;
    *) echo "gpu.sh: unknown argument '$arg' (use --device=cuda|cpu, --quick, --out-dir=DIR, --workdir=DIR, --full)" >&2; exit 2 ;;
  esac
done
if [[ "$DEVICE" == cuda* ]] && ! python -c 'import torch, sys; sys.exit(not torch.cuda.is_available())'; then
  echo "gpu.sh: --device=$DEVICE but torch sees no CUDA device; run it on the GPU machine or pass --device=cpu" >&2
  exit 2
fi
SUFFIX="${DEVICE%%:*}"
[ ${#QUICK[@]} -gt 0 ] && SUFFIX="${SUFFIX}_quick"
mkdir -p "$OUT_DIR"
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 TQDM_DISABLE=1 PYTHONUNBUFFERED=1

if [ "$FULL" = 1 ]; then
  started=$SECONDS
  orthoskill-bench --preset=full --device="$DEVICE" --jobs=8 --threads=2 --workdir="$WORKDIR-full" \
    --report_dir=docs/results/full
  echo "gpu.sh: orthoskill-bench --preset=full took $((SECONDS - started)) s; report in docs/results/full/"
  exit 0
fi

run() {  # name, then the module's arguments; prints how long each benchmark took
  local name="$1"; shift
  local started=$SECONDS
  python -m "orthoskill_bench.perf.$name" --device="$DEVICE" "${QUICK[@]}" "$@"
  echo "gpu.sh: $name took $((SECONDS - started)) s"
}

run inference_overhead --out="$OUT_DIR/inference_overhead_${SUFFIX}.json"
run inference_overhead --dtype=bfloat16 --sizes mid --skills 0 16 --out="$OUT_DIR/inference_overhead_bf16_${SUFFIX}.json"
run inference_overhead --sizes smolvla_real xvla_0.9b --batch-sizes 1 --skills 0 4 16 --reps 30 --warmup 2 \
  --out="$OUT_DIR/inference_overhead_real_size_${SUFFIX}.json"
run svd --out="$OUT_DIR/svd_${SUFFIX}.json"
run training_step --preset=smoke --steps=150 --repeats=2 --workdir="$WORKDIR" --out="$OUT_DIR/training_step_${SUFFIX}.json"
run bookkeeping --preset=smoke --stage-steps 150 400 --repeats=1 --workdir="$WORKDIR" \
  --out="$OUT_DIR/bookkeeping_${SUFFIX}.json"
echo "gpu.sh: done in $SECONDS s; results in $OUT_DIR/*_${SUFFIX}.json"

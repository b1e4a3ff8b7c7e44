#!/usr/bin/env bash
# The prepared GPU check (under 8 minutes on one GPU with 16 cores): the fine-tune, pre-training-data and
# policy benchmarks with --device=cuda, each printing its ratios, written to $OUT (default /tmp/gpu_check).
#
#     bash eval/gpu_check.sh            # from the repository root of a checkout; builds .venv if missing
#
# The planner it benchmarks is a 30-step lerobot-train checkpoint on generated buffers
# (eval.runs.build_planner, reused when $OUT has one): compute does not depend on the weights. Record what it
# prints in docs/benchmarks.md, "GPU".
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-/tmp/gpu_check}"
mkdir -p "$OUT"
make venv >"$OUT/venv.log" 2>&1 || { tail -20 "$OUT/venv.log"; exit 1; }
PY=.venv/bin/python
export MUJOCO_GL=egl PYOPENGL_PLATFORM=egl HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')"
  nproc
} | tee "$OUT/machine.txt"

PLANNER="$("$PY" -c 'import sys; from pathlib import Path; from eval.runs import build_planner
print(build_planner(Path(sys.argv[1]), steps=30))' "$OUT/planner")"

run() {  # name, time limit in seconds, command...
  local name=$1 limit=$2; shift 2
  echo "== $name" | tee -a "$OUT/summary.txt"
  if timeout "$limit" "$@" >"$OUT/$name.log" 2>&1; then
    grep -E "ratio|x[0-9]|steps/s|goal|per 4000" "$OUT/$name.log" | tee -a "$OUT/summary.txt"
  else
    echo "$name failed or ran past ${limit}s; last lines:" | tee -a "$OUT/summary.txt"
    tail -15 "$OUT/$name.log" | tee -a "$OUT/summary.txt"
  fi
}
run bench_finetune 200 "$PY" -m eval.bench_finetune --policy_path="$PLANNER" --device=cuda --n_envs=16 \
  --torch_threads=2 --repeats=2 --previous
run bench_pretrain_data 150 "$PY" -m eval.bench_pretrain_data --device=cuda --threads=4 --num_workers=4 \
  --big_frames=0 --reference_steps=0
run bench_policy 90 "$PY" -m eval.bench_policy --device=cuda --quick
echo "written: $OUT/summary.txt and one log per benchmark"

#!/usr/bin/env bash
# The CUDA paths, in one call of at most 8 minutes on one GPU (an H100 / A100), offline:
#   bash benchmarks/gpu_check.sh [--wheels DIR] [--budget SECONDS] [--only STEP,...] [OUT_DIR]
# --wheels DIR: first install the wheels of benchmarks/gpu_wheels.sh from DIR, without an index (the
# machine needs a CUDA or ROCm build of torch with numpy, pyarrow, scipy, typer, rich, protobuf and
# matplotlib). conquer runs from this checkout (PYTHONPATH), so nothing is built.
# Steps (each prints one line "gpu-check STEP: ok|FAILED ... | summary"; a failing step says why in
# that line and the next steps still run; the exit status is 1 when any failed):
#   env             torch, CUDA, the GPU, the sparse backend chosen (CONQUER_SPARSE_BACKEND)
#   cuda_tests      tests/cuda: CUDA against CPU where the backend has a CPU path, AMP training steps
#   parity_BACKEND  tests/cuda/test_sparse_parity.py under each installed backend that serves CUDA:
#                   every sparse layer kind and the tiny backbone against golden spconv CPU outputs, fp32 and AMP
#   inference       paper-size forward ms/frame by stage (benchmarks/model.py; the paper: 70 ms on an A100)
#   train_step      paper-config training steps on full-resolution frames, fp32 and AMP: s/step, peak memory
#   nccl            torchrun + DDP on 2 GPUs when there are 2, else a one-rank NCCL group around a DDP layer
# --budget (default 470 s) caps the whole: each step's own limit is cut to what is left.
# Logs: OUT_DIR/<step>.log (default OUT_DIR: a temporary folder).
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
WHEELS= BUDGET=470 ONLY= OUT=
while [ $# -gt 0 ]; do
  case $1 in
    --wheels) WHEELS=$2; shift 2 ;;
    --budget) BUDGET=$2; shift 2 ;;
    --only) ONLY=,$2,; shift 2 ;;
    -h|--help) sed -n 2,19p "$0"; exit 0 ;;
    -*) echo "gpu_check.sh: unknown option $1" >&2; exit 2 ;;
    *) OUT=$1; shift ;;
  esac
done
if [ -x .venv/bin/python ]; then PY=${PY:-.venv/bin/python}; else PY=${PY:-python3}; fi
OUT=${OUT:-$(mktemp -d -t conquer-gpu-check-XXXX)}
mkdir -p "$OUT"
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH}
START=$SECONDS FAILED=()

# step NAME LIMIT SUMMARY COMMAND...: run COMMAND under min(LIMIT, what is left of the budget), its
# output in OUT/NAME.log; then one line: ok or FAILED (exit status or timeout, and the log's last
# error line), the seconds, and SUMMARY (a shell function of the log file) of what it printed.
step() {
  local name=$1 limit=$2 summary=$3; shift 3
  case $name in parity_*) local kind=parity ;; *) local kind=$name ;; esac
  if [ -n "$ONLY" ] && [[ $ONLY != *",$kind,"* && $ONLY != *",$name,"* ]]; then return 0; fi
  local left=$((BUDGET - (SECONDS - START)))
  [ "$left" -lt "$limit" ] && limit=$left
  local log=$OUT/$name.log t0=$SECONDS rc
  if [ "$limit" -le 0 ]; then
    echo "gpu-check $name: FAILED (not run: the ${BUDGET} s budget is spent)"; FAILED+=("$name"); return 0
  fi
  timeout --kill-after=10 "$limit" "$@" >"$log" 2>&1; rc=$?
  local took=$((SECONDS - t0)) info
  info=$($summary "$log" 2>/dev/null | tr -s ' \n' ' ' | sed 's/ $//')
  if [ $rc -eq 0 ]; then
    echo "gpu-check $name: ok in ${took} s | ${info}"
  else
    local why="exit $rc"
    [ $rc -eq 124 ] || [ $rc -eq 137 ] && why="timed out after ${limit} s"
    local last
    last=$(grep -E "Error|error:|FAILED|failed|assert" "$log" | tail -1 | cut -c1-220)
    last=${last:-$(tail -1 "$log" | cut -c1-220)}
    [[ $last == *"$info"* ]] && info=  # the summary would only repeat the error
    echo "gpu-check $name: FAILED ($why: $last) in ${took} s${info:+ | $info}"
    FAILED+=("$name")
  fi
}

last_line() { tail -1 "$1"; }
pytest_line() { grep -E "^=+ .*(passed|failed|error|skipped).* =+$|^[0-9]+ (passed|failed|skipped|error)|^no tests ran" "$1" \
  | tail -1 | tr -d '='; }
parity_line() {
  pytest_line "$1"
  awk '/^parity / { e = $NF + 0; k = $(NF - 1); if (e > m[k]) m[k] = e; seen[k] = 1 }
       END { for (k in seen) printf "; largest relative error %s %.1e", k, m[k] }' "$1"
}
ms_lines() { grep -E " ms" "$1" | sed 's/  */ /g' | paste -sd';' -; }
step_lines() { grep -E "s/step" "$1" | sed 's/  */ /g' | paste -sd';' -; }

if [ -n "$WHEELS" ]; then
  step install 120 last_line "$PY" -m pip install --no-index --no-deps --find-links "$WHEELS" "$WHEELS"/*.whl
fi

step env 60 last_line "$PY" -c "
import sys, torch
from conquer.ops.sparse_backend import BACKEND
cuda = torch.version.cuda or ('ROCm ' + str(torch.version.hip) if getattr(torch.version, 'hip', None) else 'none')
line = (f'torch {torch.__version__}, CUDA {cuda}, Python {sys.version.split()[0]}, sparse backend {BACKEND.name} '
        f'{BACKEND.version}')
if not torch.cuda.is_available():
    sys.exit(line + ': torch sees no CUDA device (install a CUDA build of torch, docs/install.md \"GPU install\")')
try:
    import triton
    line += f', triton {triton.__version__}'
except ImportError:
    pass
print(line + f', {torch.cuda.device_count()} x {torch.cuda.get_device_name()}')
"
step cuda_tests 150 pytest_line "$PY" -m pytest -q -p no:cacheprovider tests/cuda -m cuda -rs \
  --ignore tests/cuda/test_sparse_parity.py
for backend in spconv spconv-triton; do
  if "$PY" -c "from conquer.ops.sparse_backend import select_backend as s; import sys; sys.exit(not s('$backend').cuda)" \
      >/dev/null 2>&1; then
    step "parity_$backend" 90 parity_line env CONQUER_SPARSE_BACKEND="$backend" \
      "$PY" -m pytest -q -s -p no:cacheprovider tests/cuda/test_sparse_parity.py -m cuda -rs
  fi
done
step inference 90 ms_lines "$PY" benchmarks/model.py --config configs/voxel_detr_wod.toml --device cuda --repeat 10
step train_step 180 step_lines "$PY" benchmarks/cuda_train_step.py --configs voxel_detr_wod conquer_wod \
  --frames 4 --steps 6 --batch-size 2 --amp both --work "$OUT/train_step"

nccl_one_rank() {
  "$PY" -c "
import os, torch, torch.distributed as dist
os.environ.setdefault('MASTER_ADDR', '127.0.0.1'); os.environ.setdefault('MASTER_PORT', '29512')
dist.init_process_group('nccl', rank=0, world_size=1)
layer = torch.nn.parallel.DistributedDataParallel(torch.nn.Linear(8, 8).cuda(), device_ids=[0])
layer(torch.randn(4, 8, device='cuda')).sum().backward()
x = torch.ones(3, device='cuda'); dist.all_reduce(x)
assert x.tolist() == [1.0, 1.0, 1.0]
print('NCCL', torch.cuda.nccl.version(), 'one rank: DDP forward/backward and all_reduce ok')
dist.destroy_process_group()
"
}
nccl_two_ranks() {
  set -e
  "$PY" -m conquer_cli -q synth "$OUT/ddp/raw" --segments 2 --frames 4 --preset tiny --workers 1
  "$PY" -m conquer_cli -q prepare "$OUT/ddp/raw" "$OUT/ddp/cache" --split train --config configs/voxel_detr_tiny.toml \
    --workers 1
  "$PY" -m torch.distributed.run --nproc-per-node 2 -m conquer_cli train --config configs/voxel_detr_tiny.toml \
    --cache "$OUT/ddp/cache/train" --name ddp --runs "$OUT/ddp/runs" --max-steps 4 --device cuda
  echo "torchrun 2 ranks: 4 DDP training steps ok"
}
export PY OUT
export -f nccl_one_rank nccl_two_ranks  # run by `timeout bash -c`: timeout runs programs, not functions
GPUS=$("$PY" -c "import torch; print(torch.cuda.device_count())" 2>/dev/null || echo 0)
if [ "$GPUS" -ge 2 ]; then step nccl 120 last_line bash -c nccl_two_ranks; else step nccl 60 last_line bash -c nccl_one_rank; fi

if [ ${#FAILED[@]} -gt 0 ]; then
  echo "gpu-check: ${#FAILED[@]} step(s) failed (${FAILED[*]}) in $((SECONDS - START)) s; logs in $OUT"
  exit 1
fi
echo "gpu-check: every step passed in $((SECONDS - START)) s; logs in $OUT"

#!/usr/bin/env bash
# The CUDA paths, once, on one GPU machine (budget: under 8 minutes on one H100 / A100):
#   1. the environment: torch CUDA build, spconv CUDA build, the GPU's name
#   2. tests/cuda: spconv, BoxAttention and a detector forward, CUDA against CPU; AMP training steps
#   3. paper-size inference ms/frame by stage (benchmarks/model.py; the paper: 70 ms on an A100)
#   4. paper-config training steps on full-resolution frames, fp32 (the paper's) and AMP: s/step and peak memory
#   5. NCCL with DDP: the trainer under torchrun on 2 GPUs when there are 2, else a one-rank
#      NCCL process group around a DDP-wrapped layer (the trainer wraps in DDP only with >1 rank)
# Run from the repository root after the GPU install (docs/install.md, "GPU install"):
#   bash benchmarks/gpu_check.sh [OUT_DIR]      (default OUT_DIR: a temporary folder)
# Every step's output goes to OUT_DIR/<step>.log as well; a failing step stops the script.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${1:-$(mktemp -d -t conquer-gpu-check-XXXX)}
mkdir -p "$OUT"
step() {  # step NAME COMMAND...: run, tee to OUT/NAME.log, time it
  local name=$1; shift
  echo "== $name: $*"
  local t0=$SECONDS
  "$@" 2>&1 | tee "$OUT/$name.log"
  echo "== $name: $((SECONDS - t0)) s"
}

step env "$PY" -c "
import sys, torch
if not torch.cuda.is_available():
    sys.exit('gpu check: torch sees no CUDA device (torch ' + torch.__version__ + '): install a CUDA build, docs/install.md \'GPU install\'')
import spconv, spconv.pytorch
print('torch', torch.__version__, 'CUDA', torch.version.cuda, '|', torch.cuda.get_device_name(), '| GPUs:', torch.cuda.device_count())
print('spconv', getattr(spconv, '__version__', '?'))
"
step cuda_tests "$PY" -m pytest -q -p no:cacheprovider tests/cuda -m cuda -rs
step inference_wod "$PY" benchmarks/model.py --config configs/voxel_detr_wod.toml --device cuda --repeat 10
step inference_wide "$PY" benchmarks/model.py --config configs/conquer_wide_wod.toml --device cuda --repeat 10
step train_step "$PY" benchmarks/cuda_train_step.py --configs voxel_detr_wod conquer_wod conquer_wod_released --frames 4 --steps 6 \
  --batch-size 2 --amp both --work "$OUT/train_step"

GPUS=$("$PY" -c "import torch; print(torch.cuda.device_count())")
if [ "$GPUS" -ge 2 ]; then
  step ddp_data "$PY" -m conquer_cli -q synth "$OUT/ddp/raw" --segments 2 --frames 4 --preset tiny --workers 1
  step ddp_prepare "$PY" -m conquer_cli -q prepare "$OUT/ddp/raw" "$OUT/ddp/cache" --split train \
    --config configs/voxel_detr_tiny.toml --workers 1
  step ddp_train "$PY" -m torch.distributed.run --nproc-per-node 2 -m conquer_cli train \
    --config configs/voxel_detr_tiny.toml --cache "$OUT/ddp/cache/train" --name ddp --runs "$OUT/ddp/runs" \
    --max-steps 4 --device cuda
else
  step nccl_one_rank "$PY" -c "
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
fi
echo "gpu check: every step passed; logs in $OUT"

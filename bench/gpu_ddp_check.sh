#!/usr/bin/env bash
# On a machine with one GPU: train a small conv net for a few iterations twice, once as a plain
# process (--gpu 0) and once as a 1-process torch.distributed job under torchrun (NCCL, the same
# all-reduce / broadcast / gather path that several GPUs take), then print the largest relative
# weight difference max|a-b| / max(1, max|b|) and PASS (<= 1e-5) or FAIL.
#
#   bench/gpu_ddp_check.sh            # from the repository root; ITERS=20 by default
#   ITERS=50 PYTHON=.venv/bin/python bench/gpu_ddp_check.sh
#
# With 2+ GPUs it also runs --gpu 0,1 (the built-in launcher) against one process with twice the
# batch, the multi-GPU form of tests/test_distributed.py.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || PY=python3
ITERS="${ITERS:-20}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
cd "$WORK"

"$PY" - "$ITERS" <<'EOF'
import sys
from pathlib import Path
import h5py, numpy as np
iters = int(sys.argv[1])
rng = np.random.default_rng(0)
with h5py.File("train.h5", "w") as f:
    f["data"] = rng.normal(size=(256, 3, 32, 32)).astype(np.float32)
    f["label"] = rng.normal(size=(256, 7)).astype(np.float32)
Path("train_list.txt").write_text("train.h5\n")
net = """name: "ddp_check"
layer { name: "data" type: "HDF5Data" top: "data" top: "label"
  hdf5_data_param { source: "train_list.txt" batch_size: BATCH shuffle: true } }
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
  convolution_param { num_output: 16 kernel_size: 3 pad: 1
    weight_filler { type: "gaussian" std: 0.1 } bias_filler { type: "constant" value: 0.1 } } }
layer { name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }
layer { name: "pool1" type: "Pooling" bottom: "conv1" top: "pool1"
  pooling_param { pool: MAX kernel_size: 2 stride: 2 } }
layer { name: "ip1" type: "InnerProduct" bottom: "pool1" top: "ip1"
  inner_product_param { num_output: 64 weight_filler { type: "xavier" } } }
layer { name: "relu2" type: "ReLU" bottom: "ip1" top: "ip1" }
layer { name: "pred" type: "InnerProduct" bottom: "ip1" top: "pred"
  inner_product_param { num_output: 7 weight_filler { type: "gaussian" std: 0.05 } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "pred" bottom: "label" top: "loss" }
"""
for b in (16, 32):
    Path(f"net{b}.prototxt").write_text(net.replace("BATCH", str(b)))
for name, b in (("plain", 16), ("ddp", 16), ("two", 16), ("big", 32)):
    Path(f"{name}.prototxt").write_text(
        f'net: "net{b}.prototxt"\nbase_lr: 0.01 momentum: 0.9 lr_policy: "step" gamma: 0.5 '
        f'stepsize: {max(1, iters // 2)} weight_decay: 0.0005 clip_gradients: 10\n'
        f'max_iter: {iters} display: {max(1, iters // 4)} random_seed: 1\n'
        f'snapshot_prefix: "{name}" solver_mode: GPU\n')
EOF

compare() {  # compare A B LIMIT: largest relative difference of two caffemodels
  "$PY" - "$1" "$2" "$3" <<'EOF'
import sys
import numpy as np
from posenet_euler.caffe.io import read_caffemodel
a, b = (read_caffemodel(p) for p in sys.argv[1:3])
limit = float(sys.argv[3])
worst = max(float(np.abs(x - y).max()) / max(1.0, float(np.abs(y).max()))
            for k in a for x, y in zip(a[k], b[k]))
print(f"  max relative weight difference: {worst:.3e}  "
      f"{'PASS' if worst <= limit else 'FAIL'} (limit {limit:g})")
EOF
}

timed() {  # LOG=file timed CMD...: run, keep stderr in LOG, print the wall time and last loss
  local t0 t1
  t0=$(date +%s%N)
  "$@" 2> "$LOG" || { tail -20 "$LOG"; exit 1; }
  t1=$(date +%s%N)
  echo "  $(( (t1 - t0) / 1000000 )) ms wall (start-up included); last loss line:" \
       "$(grep -o 'Iteration [0-9]*, loss = .*' "$LOG" | tail -1)"
}

"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA'; print('GPUs:', torch.cuda.device_count(), torch.cuda.get_device_name(0), 'torch', torch.__version__, 'NCCL', torch.cuda.nccl.version())"
echo "plain process, --gpu 0:"
LOG=plain.log timed "$PY" -m posenet_euler train --solver plain.prototxt --gpu 0
echo "torchrun --nproc_per_node 1 (NCCL, world size 1), --gpu 0:"
LOG=ddp.log timed "$PY" -m torch.distributed.run --standalone --nproc_per_node 1 \
  -m posenet_euler train --solver ddp.prototxt --gpu 0
grep -q "Distributed training: 1 processes (nccl)" ddp.log || { echo "FAIL: not distributed"; exit 1; }
compare "ddp_iter_$ITERS.caffemodel" "plain_iter_$ITERS.caffemodel" 1e-5

if [ "$("$PY" -c 'import torch; print(torch.cuda.device_count())')" -ge 2 ]; then
  echo "--gpu 0,1 (2 ranks x batch 16) vs one process x batch 32:"
  LOG=two.log timed "$PY" -m posenet_euler train --solver two.prototxt --gpu 0,1
  LOG=big.log timed "$PY" -m posenet_euler train --solver big.prototxt --gpu 0
  # Kernels for batch 16 and 32 round differently (cuDNN / cuBLAS pick by shape): looser limit.
  compare "two_iter_$ITERS.caffemodel" "big_iter_$ITERS.caffemodel" 1e-4
fi

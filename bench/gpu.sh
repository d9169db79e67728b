#!/usr/bin/env bash
# One GPU, one run of a few minutes, every GPU figure: training throughput of the full PoseNet-Euler
# GoogLeNet at batch 64, end to end from an LMDB (synthetic frames built with the project's own
# `posenet-euler lmdb`), fp32 and AMP (bf16 / fp16) with channels_last + cudnn.benchmark, plus random
# Input data (no data pipeline) and ours vs the hand-written model.  Goal: >= 4,000 images/s with AMP
# on one H100.  Then bench/gpu_ddp_check.sh (torchrun/NCCL against a plain process).  The last
# line printed is one JSON object (also written to $OUT), with "ddp_check": PASS / FAIL.
# Every step is under a timeout; all of them together stay under 10 minutes (30 + 60 + 90 + 300 +
# 100 s), so the whole GPU item is this one script, run once when a device is lent.
#
#   bench/gpu.sh                       # from anywhere; .venv/bin/python if present
#   OUT=gpu.json FRAMES=512 BATCH=64 ITERS=30 COMPILE=1 bench/gpu.sh
#
# If the LMDB cannot be built, the run goes on with random Input data and its JSON says so.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || PY="$(command -v python3)"
FRAMES="${FRAMES:-256}"
BATCH="${BATCH:-64}"
ITERS="${ITERS:-30}"
WARMUP="${WARMUP:-10}"
BUDGET="${BUDGET:-240}"          # seconds for the timed variants (their process: +60)
OUT="${OUT:-$ROOT/bench/results_gpu.json}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
cd "$ROOT"

echo "[gpu.sh] $(date -Is) $(nvidia-smi -L 2>/dev/null | head -1 || echo 'no nvidia-smi')" >&2
timeout 30 "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" || {
  echo '{"error": "CUDA is not available to torch on this machine"}'; exit 1; }

LMDB_ARGS=()
if timeout 60 "$PY" -c "
from posenet_euler.data.fixtures import make_7scenes
make_7scenes('$WORK/scene', train=((1, $FRAMES),), test=((2, 16),), size=(640, 480))
" >&2 && timeout 90 "$PY" -m posenet_euler lmdb "$WORK/scene" --out "$WORK/lmdb" --quiet >&2; then
  LMDB_ARGS=(--lmdb "$WORK/lmdb")
  echo "[gpu.sh] LMDB of $FRAMES synthetic 640x480 frames (resized 455x256) built" >&2
else
  echo "[gpu.sh] LMDB build failed: timing random Input data only" >&2
fi

EXTRA=()
[ "${COMPILE:-0}" = "1" ] && EXTRA+=(--compile)
set +e
timeout $((BUDGET + 60)) "$PY" "$ROOT/bench/bench_gpu.py" "${LMDB_ARGS[@]}" --batch "$BATCH" \
  --iters "$ITERS" --warmup "$WARMUP" --budget "$BUDGET" "${EXTRA[@]}" > "$WORK/out.txt"
rc=$?
set -e
if [ $rc -ne 0 ]; then
  echo "{\"error\": \"bench_gpu.py exited with $rc (124: timeout)\"}" | tee "$OUT"
  exit $rc
fi
LINE="$(grep '^{' "$WORK/out.txt" | tail -1)"
DDP="not run"
if timeout 100 "$ROOT/bench/gpu_ddp_check.sh" > "$WORK/ddp.txt" 2>&1; then
  DDP="$(grep -o 'PASS\|FAIL' "$WORK/ddp.txt" | sort -u | tr '\n' ' ' | sed 's/ $//')"
else
  DDP="failed or timed out (exit $?)"
fi
cat "$WORK/ddp.txt" >&2
LINE="$("$PY" -c 'import json, sys; d = json.loads(sys.argv[1]); d["ddp_check"] = sys.argv[2]; print(json.dumps(d))' "$LINE" "$DDP")"
echo "$LINE" > "$OUT"
echo "[gpu.sh] wrote $OUT" >&2
echo "$LINE"

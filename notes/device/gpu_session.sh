#!/usr/bin/env bash
# One prepared call for a session that is lent a GPU (device tool, `run`), sized for its 15 minutes:
#   run(command="bash notes/device/gpu_session.sh", timeout_s=580)
# The GPU image has torch, onnxruntime, opencv, scikit-image, pytest, yaml, tqdm, matplotlib and
# tensorboard, not rclpy or mcap: the checks below need none of those (bench skips the node part).
# Not yet run on a GPU (written 2026-12-16 on the CPU machine): read $OUT/*.log first.
#   1. CUDA tests of the estimator (fp16/bf16, CUDA graphs, torch.compile, pinned transfers)  ~1 min
#   2. mafnet bench on CUDA at 384x1248 (the paper's 19 ms on an RTX 4090) and 720x1280      ~3 min
#   3. a training stage from the shipped weights on the GPU, stopped by `timeout`, its last
#      checkpoint returned as fp16 weights in $OUT/stage_gpu.pt (judge with `mafnet eval` here)
set -u
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
python3 -c "import torch, onnxruntime as o; print(torch.__version__, torch.cuda.get_device_name(0), o.get_available_providers())" >> "$OUT/gpu.txt" 2>&1

timeout 120 python3 -m pytest -q -p no:cacheprovider test/test_inference.py -k "cuda or compile" > "$OUT/tests.log" 2>&1
echo "tests rc $?" >> "$OUT/tests.log"

timeout 200 python3 -m mafnet_ros.bench --device cuda --variants mafnet --sizes 384x1248,720x1280 --scales 1.0,0.5 \
    --backends auto --precisions auto --runs 30 --warmup 3 --max-seconds 5 --no-node --silent \
    --out "$OUT/bench" > "$OUT/bench.log" 2>&1
echo "bench rc $?" >> "$OUT/bench.log"

# Training: what the GPU adds is throughput; the recipe stays the shipped weights' (bf16/fp16 AMP on
# CUDA is the trainer's default). 16 cores generate the synthetic data.
timeout 230 python3 -m mafnet_ros.train --preset synthetic-cpu --init mafnet_ros/weights/mafnet.pt --device cuda \
    --seed 7 --lr 2e-4 --batch-size 16 --workers 12 --steps 3000 --ckpt-every 100 --val-every 1000 \
    --out /tmp/stage_gpu --no-progress > "$OUT/train.log" 2>&1
echo "train rc $? (124: stopped by timeout, as planned)" >> "$OUT/train.log"
python3 - >> "$OUT/train.log" 2>&1 <<'PY'
import os
from mafnet_ros.checkpoint import load_checkpoint, save_checkpoint
model, meta = load_checkpoint("/tmp/stage_gpu/last.pt")
save_checkpoint(model, os.path.join(os.environ.get("OUT", "/tmp/out"), "stage_gpu.pt"), half=True, metadata=meta)
print("saved stage_gpu.pt at step", meta.get("steps"))
PY

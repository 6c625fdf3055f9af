#!/usr/bin/env bash
# One prepared call for a session that is lent a GPU (device tool, `run`), sized for its 15 minutes:
#   run(command="bash notes/device/gpu_session.sh", timeout_s=580)
# The GPU image has torch (CUDA), onnxruntime (its CPU provider only, it seems: gpu.txt says),
# opencv, scikit-image, pytest, yaml, tqdm, matplotlib and tensorboard, not rclpy or mcap: the
# checks below need none of those (bench skips the node part). .venv does not travel (CPU torch,
# 1.9 GB): the image's python3 runs the working tree through PYTHONPATH.
# Not yet run on a GPU (written 2026-12-16 on the CPU machine, reviewed statically): read $OUT/*.log
# first. Every step has its own timeout and writes as it goes (bench.json after each
# configuration); worst case ~550 s; 7 files come back (the tool returns at most 8).
#   1. CUDA tests of the estimator (fp16/bf16, CUDA graphs, torch.compile, pinned transfers)   <=100 s
#   2. mafnet bench on CUDA at 384x1248 (the paper's 19 ms on an RTX 4090) and 720x1280,
#      eager and CUDA graphs in every precision; one torch.compile configuration (cold compile)   <=190 s
#   3. a training stage from the shipped weights on the GPU, stopped by `timeout`, its last
#      checkpoint returned as fp16 weights in $OUT/stage_gpu.pt (judge with `mafnet eval` here)   <=200 s
# Rebuild bench's table and plot here from the JSON: bench.format_table / bench.plot.
set -u
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
{ timeout 20 nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  timeout 40 python3 -c "import torch, onnxruntime as o; print(torch.__version__, torch.cuda.get_device_name(0), o.get_available_providers())"
} > "$OUT/gpu.txt" 2>&1

# -v: a kill still shows which test ran (the CPU compile test is left out: no GPU content, ~1 min)
timeout 100 python3 -m pytest -v -rA -p no:cacheprovider test/test_inference.py -k cuda > "$OUT/tests.log" 2>&1
echo "tests rc $?" >> "$OUT/tests.log"

B="--device cuda --variants mafnet --no-node --no-opencv --runs 20 --warmup 2 --max-seconds 2"  # progress in bench.log
timeout 110 python3 -m mafnet_ros.bench $B --sizes 384x1248,720x1280 --scales 1.0,0.5 \
    --backends torch,torch-cudagraphs --precisions auto --out "$OUT/bench" > "$OUT/bench.log" 2>&1
echo "bench rc $?" >> "$OUT/bench.log"
# one cold Inductor compile: each (size, precision) compiles anew, a minute or so apiece
timeout 80 python3 -m mafnet_ros.bench $B --sizes 384x1248 --scales 1.0 --backends torch-compile --precisions fp16 \
    --out "$OUT/bench_compile" >> "$OUT/bench.log" 2>&1
echo "bench compile rc $?" >> "$OUT/bench.log"
rm -f "$OUT"/bench*/bench.png "$OUT"/bench*/bench.txt

# Training: what the GPU adds is throughput; the recipe stays the shipped weights' except that CUDA
# autocast is fp16 with GradScaler (the CPU stages ran bf16). 16 cores generate the synthetic data.
timeout 170 python3 -m mafnet_ros.train --preset synthetic-cpu --init mafnet_ros/weights/mafnet.pt --device cuda \
    --seed 7 --lr 2e-4 --batch-size 16 --workers 12 --steps 3000 --ckpt-every 100 --val-every 1000 \
    --out /tmp/stage_gpu --no-progress > "$OUT/train.log" 2>&1
echo "train rc $? (124: stopped by timeout, as planned)" >> "$OUT/train.log"
timeout 30 python3 - >> "$OUT/train.log" 2>&1 <<'PY'
import os
from mafnet_ros.checkpoint import load_checkpoint, save_checkpoint
model, meta = load_checkpoint("/tmp/stage_gpu/last.pt")
save_checkpoint(model, os.path.join(os.environ.get("OUT", "/tmp/out"), "stage_gpu.pt"), half=True, metadata=meta)
print("saved stage_gpu.pt at step", meta.get("steps"))
PY

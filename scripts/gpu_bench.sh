#!/usr/bin/env bash
# A short GPU call: the Odometry throughput (issue 6's 200 frames/s target) and the
# preprocessing on CUDA, with the shipped weights; reuses a carried .carry/_C.so build.
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
source scripts/gpu_build.sh || exit 1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
stamp built
timeout 100 python benchmarks/bench_odometry.py --device cuda --frames ${FRAMES:-100} \
  --models default,lite --no-kiss --json "$OUT/bench_odometry_cuda.json" 2>&1 | tail -n 8
stamp odometry
timeout 40 python benchmarks/bench_odometry.py --device cuda --frames 30 --models default \
  --refine p2pl --no-kiss --json "$OUT/bench_odometry_cuda_p2pl.json" 2>&1 | tail -n 3
stamp hybrid
timeout 30 python benchmarks/bench_preprocess.py --device cuda --scans 4 --repeats 10 \
  --json "$OUT/bench_preprocess_cuda.json" 2>&1 | tail -n 8
stamp done

#!/usr/bin/env bash
# One GPU call that checks and measures a change to the kernels, then trains in what is left:
#   1. build the CUDA extension (or use a carried .carry/_C.so) and send the build to $OUT;
#   2. simulate the training split in the background (CPU) while the CUDA tests run (GPU);
#   3. the kernel benchmark (bench_cuda.py) and, once the simulation is done, the Odometry
#      throughput benchmark (pipelined and serial in one run), on a quiet GPU;
#   4. train the default model (and lite) for the rest of the call through gpu_chunks.sh
#      (PHASE=1, warm-started from the shipped weights), which exports their float16 weights;
#      TRAIN_PHASE=3 also scores them on the test sequences after training, in the last
#      RESERVE seconds of the call (give it about 120).
# Later calls on the same warm machine: PHASE=2 scripts/gpu_chunks.sh with RUNS_ONLY.
#   TOTAL=540 bash scripts/gpu_session.sh
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT" runs
export PYTHONUNBUFFERED=1
TOTAL=${TOTAL:-540}; DATA=${DATA:-/tmp/sim}
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
source scripts/gpu_build.sh || exit 1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
so=$(python -c "import unpwc_svdlo._C as c; print(c.__file__)")
[ "$(stat -c %s "$so")" -lt 16000000 ] && cp "$so" "$OUT/_C.so"
stamp built

python scripts/make_sim_data.py "$DATA" --split legacy --workers 12 --only 00,01,02,03,04,05,06,07,08,09,10,11,13,14 \
  > runs/sim.log 2>&1 &
sim=$!
timeout 200 python -m pytest -q -rf -p no:cacheprovider -m cuda tests > "$OUT/tests_cuda.log" 2>&1
echo "cuda tests exit $?"; tail -n 15 "$OUT/tests_cuda.log"
stamp "cuda tests"
# A new kernel that failed its tests is not used for the rest of the call (its fallback is).
if grep -E "^FAILED.*(p2pl|P2PL)" "$OUT/tests_cuda.log" >/dev/null; then
  export UNPWC_P2PL_KERNEL=twopass; echo "p2pl tests failed: UNPWC_P2PL_KERNEL=twopass"; fi
if grep -E "^FAILED.*(fps|farthest).*pruned\]" "$OUT/tests_cuda.log" >/dev/null; then
  export UNPWC_FPS_KERNEL=block; echo "pruned fps tests failed: UNPWC_FPS_KERNEL=block"
elif grep -E "^FAILED.*(fps|farthest)" "$OUT/tests_cuda.log" >/dev/null; then
  export UNPWC_FPS_KERNEL=pruned; echo "fps tests failed: UNPWC_FPS_KERNEL=pruned"; fi
timeout 120 python benchmarks/bench_cuda.py --json "$OUT/bench_cuda.json" > "$OUT/bench_cuda.log" 2>&1
echo "bench_cuda exit $?"; grep -E "farthest|p2pl|knn|voxel|normals|bandwidth|target|MET|MISS" \
  "$OUT/bench_cuda.log" | head -n 40
stamp "kernel bench"
wait $sim; echo "sim exit $?"; stamp simulated
timeout 110 python benchmarks/bench_odometry.py --device cuda --frames 200 --models lite,default \
  --no-kiss --json "$OUT/bench_odometry_cuda.json" > "$OUT/bench_odometry.log" 2>&1
echo "bench_odometry exit $?"; tail -n 12 "$OUT/bench_odometry.log"
timeout 90 python benchmarks/bench_odometry.py --device cuda --frames 200 --models lite,default \
  --no-kiss --no-prepare-ahead --json "$OUT/bench_odometry_cuda_reading_only.json" \
  > "$OUT/bench_odometry_reading.log" 2>&1
echo "bench_odometry --no-prepare-ahead exit $?"; tail -n 8 "$OUT/bench_odometry_reading.log"
stamp "odometry bench"

left=$(( TOTAL - ($(date +%s) - t0) - ${RESERVE:-40} ))
if [ "$left" -gt 60 ]; then
  SIM=0 TESTS=0 PHASE=${TRAIN_PHASE:-1} ODO_BENCH=0 BUDGET=$left INIT_DIR=src/unpwc_svdlo/weights RUNS_ONLY="${RUNS_ONLY:-default lite}" \
    bash scripts/gpu_chunks.sh 2>&1 | tail -n 25
fi
stamp done

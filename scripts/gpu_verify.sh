#!/usr/bin/env bash
# One short GPU call that checks and measures the kernels, for a session with little device
# time left (no simulation, no training): in order of what matters most, so that a call cut
# short by the device budget still brings back the first steps' logs through $OUT:
#   1. build the CUDA extension;
#   2. the kernel-level CUDA tests (tests/test_cuda.py: every kernel variant, including the
#      selectable pruned2 FPS and fused/split p2pl forwards); with TEST_K only those that
#      match it first (pytest -k), the others after the benchmarks;
#   3. bench_cuda.py (every op and every selectable kernel in one run);
#   4. bench_odometry.py on CUDA (pipelined, with run's CUDA stage thread by default, and
#      serial in one run, plus --breakdown's timed parts), lite and default, then again with
#      reading alone ahead
#      (--no-prepare-ahead; AHEAD_S=0 skips it);
#   5. with PROF_S > 0, benchmarks/profile_model.py (where the forward's time goes);
#   6. with HIGH_S > 0, tests/test_cuda_highlevel.py (network, Odometry, trainer on CUDA).
# Wheels in .whl/ (carry it: torch-fps, the Triton FPS peer) are installed without network.
#   bash scripts/gpu_verify.sh
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" | tee -a "$OUT/stamps.txt"; }
source scripts/gpu_build.sh > "$OUT/build_info.txt" 2>&1 || { cat "$OUT/build_info.txt"; exit 1; }
cat "$OUT/build_info.txt"
# The built extension back through $OUT (.carry/_C.so for a later call: gpu_build.sh uses it).
python -c "import unpwc_svdlo._C as c; print(c.__file__)" 2>/dev/null | xargs -r -I{} cp {} "$OUT/_C.so"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
stamp built
if ls .whl/*.whl > /dev/null 2>&1; then
  python -m pip install -q --no-deps --no-index .whl/*.whl > "$OUT/wheels.log" 2>&1
  echo "wheels from .whl: exit $?"
fi
timeout "${TEST_S:-170}" python -m pytest -q -rf -p no:cacheprovider -m cuda tests/test_cuda.py \
  -k "${TEST_K:-cuda}" > "$OUT/tests_cuda.log" 2>&1
echo "cuda tests exit $?"; tail -n 12 "$OUT/tests_cuda.log"
stamp "cuda tests"
timeout "${BENCH_S:-110}" python benchmarks/bench_cuda.py --json "$OUT/bench_cuda.json" \
  > "$OUT/bench_cuda.log" 2>&1
echo "bench_cuda exit $?"; grep -E "farthest|p2pl|knn|voxel|normals|bandwidth|target|MET|MISS" \
  "$OUT/bench_cuda.log" | head -n 40
stamp "kernel bench"
if [ "${ODO_S:-110}" -gt 0 ]; then   # ODO_S=0 skips it (timeout 0 would mean no limit)
  timeout "${ODO_S:-110}" python benchmarks/bench_odometry.py --device cuda --frames 200 \
    --models lite,default --no-kiss --breakdown --json "$OUT/bench_odometry_cuda.json" \
    > "$OUT/bench_odometry.log" 2>&1
  echo "bench_odometry exit $?"; tail -n 8 "$OUT/bench_odometry.log"
  stamp "odometry bench"
fi
if [ "${AHEAD_S:-90}" -gt 0 ]; then   # reading alone ahead, the stage thread off
  timeout "${AHEAD_S:-90}" python benchmarks/bench_odometry.py --device cuda --frames 200 \
    --models lite,default --no-kiss --no-prepare-ahead \
    --json "$OUT/bench_odometry_cuda_reading_only.json" > "$OUT/bench_odometry_reading.log" 2>&1
  echo "bench_odometry --no-prepare-ahead exit $?"; tail -n 8 "$OUT/bench_odometry_reading.log"
  stamp "odometry bench, reading alone ahead"
fi
if [ "${PROF_S:-0}" -gt 0 ]; then   # where the forward's time goes (benchmarks/profile_model.py)
  timeout "${PROF_S}" python benchmarks/profile_model.py --device cuda --models default,lite \
    --json "$OUT/profile_model.json" > "$OUT/profile_model.log" 2>&1
  echo "profile_model exit $?"; grep -E "^== " "$OUT/profile_model.log"
  stamp "profile"
fi
if [ "${HIGH_S:-0}" -gt 0 ]; then
  timeout "${HIGH_S}" python -m pytest -q -rf -p no:cacheprovider -m cuda \
    tests/test_cuda_highlevel.py > "$OUT/tests_cuda_highlevel.log" 2>&1
  echo "cuda high-level tests exit $?"; tail -n 8 "$OUT/tests_cuda_highlevel.log"
  stamp "cuda high-level tests"
fi
if [ -n "${TEST_K:-}" ]; then   # the kernel tests the first round left out, in what is left
  timeout "${REST_S:-120}" python -m pytest -q -rf -p no:cacheprovider -m cuda tests/test_cuda.py \
    -k "not (${TEST_K})" > "$OUT/tests_cuda_rest.log" 2>&1
  echo "cuda tests (rest) exit $?"; tail -n 8 "$OUT/tests_cuda_rest.log"
  stamp "cuda tests (rest)"
fi

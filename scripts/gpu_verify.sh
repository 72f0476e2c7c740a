#!/usr/bin/env bash
# Check and time the CUDA kernels on a GPU machine (no simulation, no training), in order of
# what matters most, so that a run cut short still leaves the first steps' logs in OUT_DIR:
#   1. build the CUDA extension (scripts/gpu_build.sh) and copy it to OUT_DIR/_C.so;
#   2. the kernel-level CUDA tests (tests/test_cuda.py: every kernel, both float32 FPS
#      kernels by name); with TEST_K only those that match it first
#      (pytest -k), the others after the benchmarks;
#   3. bench_cuda.py (every op and every selectable kernel in one run);
#   4. bench_odometry.py on CUDA (pipelined, with run's CUDA stage thread by default, and
#      serial in one run, plus --breakdown's timed parts), lite and default, then again with
#      reading alone ahead (--runner prefetch; AHEAD_S=0 skips it);
#   5. with PROF_S > 0, benchmarks/profile_model.py (where the forward's time goes);
#   6. with HIGH_S > 0, tests/test_cuda_highlevel.py (network, Odometry, trainer on CUDA).
# TEST_S, BENCH_S, ODO_S, AHEAD_S, PROF_S, HIGH_S, REST_S: each step's time limit in seconds.
# Wheels in .whl/ (e.g. torch-fps, the Triton FPS peer) are installed without network.
#   bash scripts/gpu_verify.sh OUT_DIR
set -uo pipefail
OUT_DIR=${1:?usage: scripts/gpu_verify.sh OUT_DIR (options as environment variables: see its header)}
mkdir -p "$OUT_DIR"
export PYTHONUNBUFFERED=1
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" | tee -a "$OUT_DIR/stamps.txt"; }
source scripts/gpu_build.sh "$OUT_DIR" > "$OUT_DIR/build_info.txt" 2>&1 || { cat "$OUT_DIR/build_info.txt"; exit 1; }
cat "$OUT_DIR/build_info.txt"
# The built extension, to keep as .carry/_C.so for the next fresh machine (gpu_build.sh uses it).
python -c "import unpwc_svdlo._C as c; print(c.__file__)" 2>/dev/null | xargs -r -I{} cp {} "$OUT_DIR/_C.so"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT_DIR/gpu.txt"
stamp built
if ls .whl/*.whl > /dev/null 2>&1; then
  python -m pip install -q --no-deps --no-index .whl/*.whl > "$OUT_DIR/wheels.log" 2>&1
  echo "wheels from .whl: exit $?"
fi
timeout "${TEST_S:-170}" python -m pytest -q -rf -p no:cacheprovider -m cuda tests/test_cuda.py \
  -k "${TEST_K:-cuda}" > "$OUT_DIR/tests_cuda.log" 2>&1
echo "cuda tests exit $?"; tail -n 12 "$OUT_DIR/tests_cuda.log"
stamp "cuda tests"
timeout "${BENCH_S:-110}" python benchmarks/bench_cuda.py --json "$OUT_DIR/bench_cuda.json" \
  > "$OUT_DIR/bench_cuda.log" 2>&1
echo "bench_cuda exit $?"; grep -E "farthest|p2pl|knn|voxel|normals|bandwidth|target|MET|MISS" \
  "$OUT_DIR/bench_cuda.log" | head -n 40
stamp "kernel bench"
if [ "${ODO_S:-110}" -gt 0 ]; then   # ODO_S=0 skips it (timeout 0 would mean no limit)
  timeout "${ODO_S:-110}" python benchmarks/bench_odometry.py --device cuda --frames 200 \
    --models lite,default --no-kiss --breakdown --json "$OUT_DIR/bench_odometry_cuda.json" \
    > "$OUT_DIR/bench_odometry.log" 2>&1
  echo "bench_odometry exit $?"; tail -n 8 "$OUT_DIR/bench_odometry.log"
  stamp "odometry bench"
fi
if [ "${AHEAD_S:-90}" -gt 0 ]; then   # reading alone ahead, the stage thread off
  timeout "${AHEAD_S:-90}" python benchmarks/bench_odometry.py --device cuda --frames 200 \
    --models lite,default --no-kiss --runner prefetch \
    --json "$OUT_DIR/bench_odometry_cuda_reading_only.json" > "$OUT_DIR/bench_odometry_reading.log" 2>&1
  echo "bench_odometry --runner prefetch exit $?"; tail -n 8 "$OUT_DIR/bench_odometry_reading.log"
  stamp "odometry bench, reading alone ahead"
fi
if [ "${PROF_S:-0}" -gt 0 ]; then   # where the forward's time goes (benchmarks/profile_model.py)
  timeout "${PROF_S}" python benchmarks/profile_model.py --device cuda --models default,lite \
    --json "$OUT_DIR/profile_model.json" > "$OUT_DIR/profile_model.log" 2>&1
  echo "profile_model exit $?"; grep -E "^== " "$OUT_DIR/profile_model.log"
  stamp "profile"
fi
if [ "${HIGH_S:-0}" -gt 0 ]; then
  timeout "${HIGH_S}" python -m pytest -q -rf -p no:cacheprovider -m cuda \
    tests/test_cuda_highlevel.py > "$OUT_DIR/tests_cuda_highlevel.log" 2>&1
  echo "cuda high-level tests exit $?"; tail -n 8 "$OUT_DIR/tests_cuda_highlevel.log"
  stamp "cuda high-level tests"
fi
if [ -n "${TEST_K:-}" ]; then   # the kernel tests the first round left out, in what is left
  timeout "${REST_S:-120}" python -m pytest -q -rf -p no:cacheprovider -m cuda tests/test_cuda.py \
    -k "not (${TEST_K})" > "$OUT_DIR/tests_cuda_rest.log" 2>&1
  echo "cuda tests (rest) exit $?"; tail -n 8 "$OUT_DIR/tests_cuda_rest.log"
  stamp "cuda tests (rest)"
fi

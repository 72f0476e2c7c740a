#!/usr/bin/env bash
# One GPU call that tests what changed and times Odometry.run with and without it, on one
# simulated drive (simulated once, reused by every timed run of the call):
#   1. build the CUDA extension (scripts/gpu_build.sh);
#   2. the CUDA tests that match TEST_K (kernels, tests/test_cuda.py) and HIGH_K (network,
#      Odometry, trainer: tests/test_cuda_highlevel.py);
#   3. benchmarks/profile_model.py for the default model (eager, unchecked, graphed);
#   4. bench_odometry.py pipelined with --breakdown for MODELS, then once for each line of
#      VARIANTS ("name|env assignments|bench_odometry options", e.g.
#      "no-graphs||--no-cuda-graphs" or "nearfirst|UNPWC_KNN_SCAN=nearfirst|");
#   5. bench_cuda.py (every kernel) with BENCH_S > 0.
# Logs go to $OUT; only 8 files come back from a call, so tar them:
#   O=$OUT; export OUT=/tmp/o; bash scripts/gpu_ab.sh; tar czf $O/x.tgz -C /tmp/o .
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" | tee -a "$OUT/stamps.txt"; }
source scripts/gpu_build.sh > "$OUT/build_info.txt" 2>&1 || { cat "$OUT/build_info.txt"; exit 1; }
cat "$OUT/build_info.txt"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
stamp built
if [ -n "${TEST_K:-}" ]; then
  timeout "${TEST_S:-150}" python -m pytest -q -rf -p no:cacheprovider -m cuda tests/test_cuda.py \
    -k "$TEST_K" > "$OUT/tests_cuda.log" 2>&1
  echo "cuda tests exit $?"; tail -n 6 "$OUT/tests_cuda.log"; stamp "cuda tests"
fi
if [ -n "${HIGH_K:-}" ]; then
  timeout "${HIGH_S:-120}" python -m pytest -q -rf -p no:cacheprovider -m cuda \
    tests/test_cuda_highlevel.py -k "$HIGH_K" > "$OUT/tests_highlevel.log" 2>&1
  echo "high-level tests exit $?"; tail -n 6 "$OUT/tests_highlevel.log"; stamp "high-level tests"
fi
if [ "${PROF_S:-60}" -gt 0 ]; then
  timeout "${PROF_S:-60}" python benchmarks/profile_model.py --device cuda --models default \
    --top 20 --json "$OUT/profile.json" > "$OUT/profile.log" 2>&1
  echo "profile exit $?"; grep -E "^== " "$OUT/profile.log"; stamp profile
fi
SIM=/tmp/odo_sim; mkdir -p "$SIM"
odo() {   # odo NAME ENV OPTIONS...
  local name=$1 envs=$2; shift 2
  env $envs timeout "${ODO_S:-120}" python benchmarks/bench_odometry.py --device cuda \
    --frames "${FRAMES:-200}" --no-kiss --sim-dir "$SIM" "$@" --json "$OUT/odo_$name.json" \
    > "$OUT/odo_$name.log" 2>&1
  echo "odometry $name exit $?"; grep -E '"prefetch": [1-9]' "$OUT/odo_$name.log" \
    | python -c "import json,sys; [print(' ', r['model'], r['batch'], r['fps'], r.get('cuda_graphs')) for r in map(json.loads, sys.stdin)]"
  stamp "odometry $name"
}
odo base "" --models "${MODELS:-default,lite}" --breakdown
while IFS='|' read -r name envs opts; do
  [ -n "$name" ] || continue
  # shellcheck disable=SC2086
  odo "$name" "$envs" --models "${VARIANT_MODELS:-default}" $opts
done <<< "${VARIANTS:-}"
if [ "${BENCH_S:-0}" -gt 0 ]; then
  timeout "${BENCH_S}" python benchmarks/bench_cuda.py --json "$OUT/bench_cuda.json" \
    > "$OUT/bench_cuda.log" 2>&1
  echo "bench_cuda exit $?"; grep -E "knn" "$OUT/bench_cuda.log" | head -n 20; stamp "kernel bench"
fi

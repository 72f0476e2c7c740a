#!/usr/bin/env bash
# Issue 39's table on a GPU machine in one call, the most wanted rows first, each step under
# its own time limit so that a call cut short keeps what it measured. At most eight files
# come back: OUT_DIR/log.txt (everything printed), OUT_DIR/_C.so (the build, to keep as
# .carry/_C.so for the next fresh machine) and one JSON a benchmark:
#   1. the CUDA tests (pytest -m cuda $TEST_PATHS, default tests), summary in the log;
#                                                                           TESTS_S (240)
#   2. the network alone ($NET_MODELS, default both), eager, 1 and 2 preparing threads
#      ($NET_WORKERS), each with the batch's pairs sharing their encoding and encoded apart
#      ($NET_SHARED, default on,off), 3 runs each, then one run under the profiler (the
#      GPU's busy time);                                                   NET_S (150)
#   2b. one batched forward of each model profiled (profile_model.py), log only; PROFILE_S (60)
#   3. the same with CUDA graphs for every batch ($GRAPHS_WORKERS threads, default 2;
#      models $GRAPHS_MODELS, default both);                              GRAPHS_S (120)
#   4. the hybrid mode: network thread on, with and without the timeline,
#      and off (60 frames);                                               HYBRID_S (80 each)
#   5. the refinement step by step (profile_refine.py);                     PROF_S (40)
#   6. adapt on the default model (bench_adapt.py, $ADAPT_FRAMES (100) frames; its peer row
#      too unless ADAPT_PEER=0: every loss read at once, the backward re-checking), then
#      $ADAPT_PROFILE (10) steps of it profiled;                            ADAPT_S (150)
#   7. the GIL's share: the default model pipelined with Python's thread switch interval
#      at its 5 ms and at 0.5 ms, alternating twice (log only);           SWITCH_S (0)
#      (the first run simulates the drive if no step before did, SWITCH_SIM_S (120) more)
# A step's limit of 0 skips it.
#   bash scripts/gpu_issue39.sh OUT_DIR
set -uo pipefail
OUT_DIR=${1:?usage: scripts/gpu_issue39.sh OUT_DIR (step limits as environment variables)}
mkdir -p "$OUT_DIR"
LOG="$OUT_DIR/log.txt"
export PYTHONUNBUFFERED=1
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*" >> "$LOG"; }
source scripts/gpu_build.sh /tmp/gpu_issue39_build >> "$LOG" 2>&1 || { tail -20 "$LOG"; exit 1; }
python -c "import unpwc_svdlo._C as c; print(c.__file__)" 2>/dev/null | xargs -r -I{} cp {} "$OUT_DIR/_C.so"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >> "$LOG"
echo "host threads: $(nproc)" >> "$LOG"
stamp built
step() {   # step NAME LIMIT COMMAND...: run COMMAND under LIMIT seconds unless LIMIT is 0
  local name=$1 limit=$2; shift 2
  [ "$limit" -gt 0 ] || return 0
  timeout "$limit" "$@" 2>&1 | grep -E "^\| |^E  |^>  |^    |^  |^\{|^==|passed|failed|error|frames/s|ms a frame|steps in|profiled" >> "$LOG"
  stamp "$name (exit ${PIPESTATUS[0]})"
}
SIM="--sim-dir /tmp/gpu_issue39_sim"
step "cuda tests" "${TESTS_S:-240}" python -m pytest -q -p no:cacheprovider -m cuda \
  ${TEST_PATHS:-tests}
step "network alone, eager" "${NET_S:-150}" python benchmarks/bench_odometry.py --device cuda \
  --frames 200 --models "${NET_MODELS:-default,lite}" --no-kiss --repeat 3 \
  --workers "${NET_WORKERS:-1,2}" --shared-encoder "${NET_SHARED:-on,off}" --breakdown --device-timeline $SIM --json "$OUT_DIR/net_eager.json"
step "model profile" "${PROFILE_S:-60}" python benchmarks/profile_model.py --device cuda \
  --models default,lite --batch 16 --top 12
step "network alone, graphs" "${GRAPHS_S:-120}" python benchmarks/bench_odometry.py \
  --device cuda --frames 200 --models "${GRAPHS_MODELS:-default,lite}" --no-kiss --repeat 3 \
  --workers "${GRAPHS_WORKERS:-2}" --cuda-graphs $SIM --json "$OUT_DIR/net_graphs.json"
# The per-stage timeline's own cost on the hybrid rows: the same run with and without it
# (the third row, the network thread off, goes to the log only: eight files at most).
for way in "network-thread" "network-thread --breakdown" "no-network-thread --breakdown"; do
  tag=${way//--/}; tag=${tag// /_}
  json=(--json "$OUT_DIR/hybrid_${tag//-/_}.json"); [ "${way%% *}" = network-thread ] || json=()
  step "hybrid, --$way" "${HYBRID_S:-80}" python benchmarks/bench_odometry.py --device cuda \
    --frames 60 --models default,lite --refine p2pl --no-kiss --repeat 2 --$way \
    $SIM "${json[@]}"
done
step "refinement profile" "${PROF_S:-40}" python benchmarks/profile_refine.py --device cuda \
  --frames 30 --json "$OUT_DIR/refine.json"
peer=(--peer); [ "${ADAPT_PEER:-1}" = 0 ] && peer=()
step "adapt" "${ADAPT_S:-150}" python benchmarks/bench_adapt.py --device cuda --model default \
  --frames "${ADAPT_FRAMES:-100}" --profile "${ADAPT_PROFILE:-10}" "${peer[@]}" \
  --json "$OUT_DIR/adapt.json"
# The drive is simulated by the first of these runs unless an earlier step did: it gets
# SWITCH_SIM_S (120) more seconds for that.
extra=0; [ -f /tmp/gpu_issue39_sim/frames_200/done ] || extra=${SWITCH_SIM_S:-120}
for si in 0.005 0.0005 0.005 0.0005; do
  limit=$(( ${SWITCH_S:-0} / 4 )); [ "$limit" -gt 0 ] && limit=$(( limit + extra )) && extra=0
  step "switch interval $si s" "$limit" python benchmarks/bench_odometry.py \
    --device cuda --frames 200 --models default --no-kiss --repeat 3 --workers 2 \
    --switch-interval "$si" $SIM
done
cat "$LOG"

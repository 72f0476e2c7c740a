#!/usr/bin/env bash
# One GPU call: build, simulate the split, train runs concurrently, score them, export.
#   RUNS="default:configs/default.json lite:configs/lite.json" BUDGET=330 scripts/gpu_train.sh
# Env: RUNS (name:config[:k=v;k=v...] ...), BUDGET (s of training per run, preprocessing
# included), DATA (default /tmp/sim), SEQS (train), SMOKE=1 (tiny, for a CPU dry run),
# TESTS=1 (the full CUDA test suite first), EXPORT (run names whose weights to export).
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
DATA=${DATA:-/tmp/sim}; BUDGET=${BUDGET:-330}; DEV=${DEV:-cuda}
TRAIN=${SEQS:-00,01,02,03,04,05,06}; VAL=11; TEST=${TEST_SEQS:-07,08,09,10}
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
if [ "$DEV" = cuda ]; then source scripts/gpu_build.sh || exit 1; fi
stamp built
if [ "${TESTS:-0}" = 1 ]; then
  python -m pytest -q -p no:cacheprovider tests -x 2>&1 | tail -n 15 | tee "$OUT/tests.log"
  stamp tested
fi
python scripts/make_sim_data.py "$DATA" --workers "${WORKERS:-14}" ${SIM_ONLY:+--only $SIM_ONLY} \
  > "$OUT/sim.log" 2>&1 || { tail "$OUT/sim.log"; exit 1; }
stamp simulated
mkdir -p runs; pids=(); names=()
for spec in $RUNS; do
  IFS=: read -r name config sets <<< "$spec"
  args=(); for kv in ${sets//;/ }; do args+=(--set "$kv"); done
  python -m unpwc_svdlo.train --config "$config" --data "$DATA" --train-seqs "$TRAIN" \
    --val-seqs "$VAL" --out "runs/$name" --device "$DEV" --time-budget "$BUDGET" \
    ${EPOCHS:+--epochs $EPOCHS} "${args[@]}" > "runs/$name.log" 2>&1 &
  pids+=($!); names+=("$name")
done
for i in "${!pids[@]}"; do wait "${pids[$i]}"; echo "${names[$i]} exit $?"; done
stamp trained
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
exports=(); for n in ${EXPORT:-}; do exports+=("runs/$n:$OUT/$n.pt"); done
python scripts/eval_sim.py "$DATA" --runs $(for n in "${names[@]}"; do echo "runs/$n"; done) \
  --seqs "$TEST" --out runs/eval --device "$DEV" --export "${exports[@]}" 2>&1 | tail -n 40
stamp evaluated
tar czf "$OUT/runs.tgz" runs/*.log runs/*/config.json runs/*/log.jsonl runs/eval
ls -la "$OUT"

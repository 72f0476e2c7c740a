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
if [ "$DEV" = cuda ]; then
  if [ -f .carry/_C.so ]; then   # the CUDA build of an earlier call: skip the 65 s build
    cp .carry/_C.so src/unpwc_svdlo/_C.so && export PYTHONPATH=$PWD/src
  fi
  source scripts/gpu_build.sh || exit 1
  so=$(python -c "import unpwc_svdlo._C as c; print(c.__file__)")
  [ "$(stat -c %s "$so")" -lt 16000000 ] && cp "$so" "$OUT/_C.so"
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
fi
stamp built
if [ "${TESTS:-0}" = 1 ]; then
  mkdir -p runs
  python -m pytest -q -p no:cacheprovider tests 2>&1 | tail -n 25 | tee runs/tests.log
  stamp tested
fi
mkdir -p runs
python scripts/make_sim_data.py "$DATA" --workers "${WORKERS:-14}" ${SIM_ONLY:+--only $SIM_ONLY} \
  > runs/sim.log 2>&1 || { tail runs/sim.log; exit 1; }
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
for n in ${EXPORT32:-}; do   # float32 weights for a warm restart elsewhere, in 15 MB parts
  python -c "import torch,sys; from unpwc_svdlo.train import load_checkpoint_weights as l
c, s = l(sys.argv[1]); torch.save({'config': {'model': c.to_dict()}, 'model': s}, sys.argv[2])" \
    "runs/$n/best.pt" "runs/$n.fp32.pt" && split -b 15000000 -d "runs/$n.fp32.pt" "$OUT/$n.fp32.part"
done
tar czf "$OUT/runs.tgz" runs/*.log runs/*/config.json runs/*/log.jsonl runs/eval
ls -la "$OUT"

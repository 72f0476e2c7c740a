#!/usr/bin/env bash
# A short GPU call: build, simulate, train the default model for BUDGET seconds, export its
# weights first (so they come back even if the call is cut), then score and benchmark.
set -uo pipefail
export PYTHONUNBUFFERED=1
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
source scripts/gpu_build.sh || exit 1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p runs
python scripts/make_sim_data.py /tmp/sim --workers 15 --only ${SIM_SEQS:-00,01,02,03,04,05,06,11,07,08,09,10} \
  > runs/sim.log 2>&1 || { tail runs/sim.log; exit 1; }
stamp simulated
python -m unpwc_svdlo.train --config configs/default.json --data /tmp/sim \
  --train-seqs 00,01,02,03,04,05,06 --val-seqs 11 --out runs/default --device cuda \
  --time-budget "${BUDGET:-270}" > runs/default.log 2>&1
tail -n 12 runs/default.log; stamp trained
python scripts/eval_sim.py /tmp/sim --runs runs/default --seqs ${EVAL_SEQS:-07} --out runs/eval \
  --export "runs/default:$OUT/default.pt" 2>&1 | tail -3
cp runs/default/log.jsonl "$OUT/default_log.jsonl"; cp runs/default/config.json "$OUT/default_config.json"
stamp exported
[ "${SHORT:-0}" = 1 ] && exit 0
python scripts/eval_sim.py /tmp/sim --runs runs/default --seqs 08,09,10 --out runs/eval 2>&1 | tail -4
cp runs/eval/metrics.json "$OUT/default_metrics.json"; tar czf "$OUT/runs.tgz" runs/*.log runs/eval
stamp evaluated
timeout 60 python -m pytest -q -p no:cacheprovider tests/test_model.py tests/test_odometry.py \
  -k "cuda or CUDA" 2>&1 | tail -3
timeout 70 python benchmarks/bench_odometry.py --device cuda --frames 40 --models default \
  --no-kiss 2>&1 | tail -8
stamp done

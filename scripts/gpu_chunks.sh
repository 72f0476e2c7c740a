#!/usr/bin/env bash
# Training in resumable chunks on one GPU machine, one invocation a chunk; later chunks on
# the same machine resume from runs/ and reuse the simulated streets in DATA.
# Usage: scripts/gpu_chunks.sh OUT_DIR   (OUT_DIR receives the weights, logs and results)
#   PHASE=1 BUDGET=300 scripts/gpu_chunks.sh OUT   build, CUDA tests beside the simulation, train
#   PHASE=2 BUDGET=480 scripts/gpu_chunks.sh OUT   resume every run for BUDGET more seconds
#   PHASE=3 BUDGET=0   scripts/gpu_chunks.sh OUT   (optional training,) score all runs on the
#                                                  test streets, export, benchmark Odometry on CUDA
#   RUNS_ONLY="default lite": only these runs; TESTS=0: no CUDA tests in phase 1;
#   ODO_BENCH=0: no Odometry benchmark in phase 3
#   INIT_DIR=DIR: runs without a last.pt start from DIR/<run>.pt
#   (--init: a warm start with a fresh optimiser), e.g. INIT_DIR=src/unpwc_svdlo/weights
#   (default and lite warm-start; the lite_* ablation heads start fresh, so lite then no
#   longer shares their schedule: compare heads only among fresh runs)
#   SETS="lr=0.00025;scale_max=1.25": more config overrides for every run that starts fresh
#   (a resumed run keeps its saved config)
#   DEADLINE=540: train until this many seconds after the script started (instead of BUDGET
#   seconds of training), so a slow simulation shortens the training, not the invocation
#   Every run keeps its preprocessed frames in runs/.preprocessed, which a later chunk on the
#   machine reads back instead of preprocessing again.
#   DATA=/tmp/sim: where the streets are simulated; SIM_WORKERS=12: simulation processes;
#   SIM=0: none (the streets are there from an earlier chunk); phases 1 and 2 simulate TRAIN
#   and VAL only, phase 3 TEST too (SIM=1 in a phase-3 chunk after phase-2 ones adds just the
#   test streets)
#   KEEP=3: with keep_epochs=true in SETS, also export the KEEP latest epoch_NNN.pt this
#   invocation wrote, as OUT_DIR/<run>_eNNN.pt
# Every phase writes the float16 weights of every run (default, lite, lite_*) to OUT_DIR first.
# The runs: the default model (the paper's sizes, batch 10) and the five heads of the
# ablation on the lite backbone under one schedule (lite = its multi_svd_refine run), plus
# the lite model under bf16 autocast (the AMP check). lite_multi_svd_refine is the lite run
# again under its own name: with INIT_DIR, lite warm-starts from the shipped weights while
# the five lite_* heads all start fresh, so the ablation compares lite_* runs only.
set -uo pipefail
OUT_DIR=${1:?usage: scripts/gpu_chunks.sh OUT_DIR (options as environment variables: see its header)}
mkdir -p "$OUT_DIR" runs
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=2
DATA=${DATA:-/tmp/sim}; BUDGET=${BUDGET:-300}; PHASE=${PHASE:-1}; DEV=${DEV:-cuda}
# SPLIT=cross-domain: train and validate on that split of unpwc_svdlo.data.splits (its
# train and val roles unless TRAIN / VAL are given); the default is the legacy streets.
SPLIT=${SPLIT:-legacy}
role() { python -c "from unpwc_svdlo.data.splits import names; print(','.join(names('$SPLIT', '$1')))"; }
if [ "$SPLIT" = legacy ]; then
  TRAIN=${TRAIN:-00,01,02,03,04,05,06}; VAL=${VAL:-11,13,14}; TEST=${TEST:-07,08,09,10}
fi
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
touch runs/.call_start   # epoch_NNN.pt files newer than this are this invocation's
H='model.head='
RUNS="default:configs/default.json lite:configs/lite.json lite_amp:configs/lite.json:amp=true"
for h in multi_svd_refine multi_svd svd_po2pl svd_po2po mlp; do RUNS="$RUNS lite_$h:configs/lite.json:${H}\"$h\""; done
# RUNS_ONLY="default lite": train (and export, evaluate) only these runs.
if [ -n "${RUNS_ONLY:-}" ]; then
  keep=""; for spec in $RUNS; do [[ " $RUNS_ONLY " == *" ${spec%%:*} "* ]] && keep="$keep $spec"; done
  RUNS=$keep
fi

if [ "$DEV" = cuda ]; then
  source scripts/gpu_build.sh "$OUT_DIR" || exit 1
  nvidia-smi --query-gpu=name,memory.total,memory.used --format=csv,noheader
fi
stamp built
if [ "$SPLIT" != legacy ]; then
  TRAIN=${TRAIN:-$(role train)}; VAL=${VAL:-$(role val)}; TEST=${TEST:-$(role test)}
fi

export_weights() {
  python - "$OUT_DIR" "${KEEP:-3}" <<'EOF'
import sys
from pathlib import Path
sys.path.insert(0, "scripts")
from eval_sim import export
keep, start = int(sys.argv[2]), Path("runs/.call_start").stat().st_mtime
for run in sorted(Path("runs").iterdir()):
    name = run.name
    if name in ("default", "lite") or name.startswith("lite_"):
        if (run / "best.pt").exists() or (run / "last.pt").exists():
            export(run, Path(sys.argv[1]) / f"{name}.pt")
        epochs = sorted(p for p in run.glob("epoch_*.pt") if p.stat().st_mtime > start)
        for p in epochs[-keep:] if keep > 0 else []:
            export(p, Path(sys.argv[1]) / f"{name}_e{p.stem[len('epoch_'):]}.pt")
EOF
  pack_logs
}
# The weights do not change after training: later steps only pack the logs again.
pack_logs() {
  tar czf "$OUT_DIR/runs.tgz" runs/*.log runs/*/config.json runs/*/log.jsonl runs/eval 2>/dev/null
}

# A build made by this invocation is copied to OUT_DIR/_C.so (kept as .carry/_C.so on the next
# fresh machine with the same torch and CUDA, gpu_build.sh uses it instead of building).
if [ "${BUILT_NOW:-0}" = 1 ]; then
  so=$(python -c "import unpwc_svdlo._C as c; print(c.__file__)")
  [ "$(stat -c %s "$so")" -lt 16000000 ] && cp "$so" "$OUT_DIR/_C.so"
fi
if [ "$PHASE" = 1 ] && [ "$DEV" = cuda ] && [ "${TESTS:-1}" = 1 ]; then
  timeout 300 python -m pytest -q -p no:cacheprovider -m cuda tests > runs/tests_cuda.log 2>&1 &
  tests=$!
fi
# The test streets only for phase 3, which scores them (streets already there are kept).
SEQS="$TRAIN,$VAL"; [ "$PHASE" = 3 ] && SEQS="$SEQS,$TEST"
# SIM_TIMEOUT=S stops the simulation after S seconds (what is written stays; a later chunk
# with SIM=1 writes the rest) and then skips the training: every sequence must be there.
if [ "${SIM:-1}" = 1 ]; then
  timeout "${SIM_TIMEOUT:-0}" python scripts/make_sim_data.py "$DATA" --split "$SPLIT" \
    --workers "${SIM_WORKERS:-12}" --only "$SEQS" >> runs/sim.log 2>&1
  rc=$?; tail -n 3 runs/sim.log
  if [ "$rc" = 124 ]; then stamp "simulation stopped by SIM_TIMEOUT"; BUDGET=0; DEADLINE=
  elif [ "$rc" != 0 ]; then tail runs/sim.log; exit 1; fi
  cp "$DATA/manifest.json" "$OUT_DIR/manifest.json" 2>/dev/null
fi
stamp simulated
if [ -n "${DEADLINE:-}" ]; then
  BUDGET=$(( DEADLINE - ($(date +%s) - t0) )); [ "$BUDGET" -lt 30 ] && BUDGET=30
  stamp "training budget $BUDGET s"
fi

if [ "$BUDGET" -gt 0 ]; then
  pids=(); names=()
  for spec in $RUNS; do
    IFS=: read -r name config sets <<< "$spec"
    [ -n "${SETS:-}" ] && sets="${sets:+$sets;}$SETS"
    args=(); for kv in ${sets//;/ }; do args+=(--set "$kv"); done
    if [ -f "runs/$name/last.pt" ]; then args=(--resume); else args=(--config "$config" "${args[@]}")
      # A fresh machine: warm-start from weights an earlier chunk brought back (INIT_DIR).
      [ -n "${INIT_DIR:-}" ] && [ -f "$INIT_DIR/$name.pt" ] && args+=(--init "$INIT_DIR/$name.pt")
    fi
    python -m unpwc_svdlo.train "${args[@]}" --data "$DATA" --train-seqs "$TRAIN" \
      --val-seqs "$VAL" --out "runs/$name" --device "$DEV" --time-budget "$BUDGET" \
      --preprocess-cache runs/.preprocessed \
      >> "runs/$name.log" 2>&1 &
    pids+=($!); names+=("$name")
  done
  sleep 90; [ "$DEV" = cuda ] && nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
  for i in "${!pids[@]}"; do wait "${pids[$i]}"; echo "${names[$i]} exit $?"; done
  stamp trained
  for n in default lite lite_amp; do [ -f "runs/$n.log" ] && grep -E "validation|stopped" "runs/$n.log" | tail -n 3; done
fi
if [ -n "${tests:-}" ]; then wait $tests; tail -n 12 runs/tests_cuda.log; cp runs/tests_cuda.log "$OUT_DIR/"; stamp "cuda tests"; fi
export_weights; stamp exported

if [ "$PHASE" = 3 ]; then
  python scripts/eval_sim.py "$DATA" --runs $(for s in $RUNS; do echo "runs/${s%%:*}"; done) \
    --seqs "$TEST" --out runs/eval --device "$DEV" 2>&1 | tail -n 30
  pack_logs; stamp evaluated
  [ "$DEV" = cuda ] && [ "${ODO_BENCH:-1}" = 1 ] && timeout 150 python benchmarks/bench_odometry.py --device cuda --frames 200 --models default,lite \
    --no-kiss --json runs/eval/bench_odometry_cuda.json 2>&1 | tail -n 6
  pack_logs; stamp benchmarked
fi
ls -la "$OUT_DIR"

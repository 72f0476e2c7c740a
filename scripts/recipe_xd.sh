#!/usr/bin/env bash
# The cross-domain recipe: the shipped networks fine-tuned on the cross-domain split's
# training streets (unpwc_svdlo.data.splits, "cross-domain"), chosen on its validation
# streets, scored on its test streets. One machine a stage (a GPU, or DEVICE=cpu); each
# stage simulates the streets it needs (the simulation is seeded, so every machine makes
# the same streets).
#
#   STAGE=train scripts/recipe_xd.sh OUT   simulate train + val, fine-tune default and lite
#                                          until DEADLINE s (default 560) after the start;
#                                          OUT gets each epoch's weights (NAME_eNNN.pt,
#                                          float16, the weight average) and the logs
#   STAGE=sim scripts/recipe_xd.sh OUT     only what the train stage does before training
#                                          (simulate train + val and the LEGACY_ streets,
#                                          the CUDA tests beside), so that a train stage
#                                          on the same machine trains for its whole
#                                          DEADLINE: simulating all 80 streets takes about
#                                          8 minutes on a 16-core machine
#   STAGE=score scripts/recipe_xd.sh OUT   simulate val + test, score the shipped networks
#                                          and every CANDS/*.pt through Odometry on the
#                                          validation streets (OUT/val), choose the best
#                                          of each model there (OUT/chosen.json), and score
#                                          the chosen ones on the test streets (OUT/test):
#                                          alone, with two passes, and adapted on each
#                                          street (+adapt)
# Options (environment): INIT=DIR warm-starts a fresh train stage from DIR/NAME.pt (default
# the shipped weights, src/unpwc_svdlo/weights); CANDS=DIR (default .carry/cands) holds the
# candidates; TESTS=0 skips the CUDA tests beside the train stage's simulation; RUNS="default
# lite", a name NAME_aug training model NAME with the sensor-side augmentation (AUG) added, for
# its ablation beside NAME; DATA=/tmp/xd; WORKERS=14 simulation processes; DEVICE=cuda (cpu runs either stage
# on the CPU, the extension as installed); STEPS=400 steps an epoch; EPOCHS=60 at most;
# TEST_METHODS (default: each chosen model alone, with two passes and adapted: "D,L,D@2,L@2,
# D+adapt,L+adapt", D and L standing for the chosen default and lite); TRAIN_SEQS and
# VAL_SEQS (comma-separated names, default the split's train and val roles) train or choose
# on a subset of them, for a shorter stage; LEGACY_TRAIN and LEGACY_VAL (names of the legacy
# split, e.g. 00,01,02 and 11,13) add legacy streets to the train stage's training and
# validation streets, so that the fine-tune does not forget them (decision 106): simulated
# into LEGACY_DATA (default /tmp/legacy) and linked into DATA.
set -uo pipefail
OUT_DIR=${1:?usage: STAGE=sim|train|score scripts/recipe_xd.sh OUT_DIR}
STAGE=${STAGE:-train}
case $STAGE in sim|train|score) ;; *) echo "STAGE=$STAGE: not one of sim, train, score" >&2; exit 2;; esac
mkdir -p "$OUT_DIR" runs
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=2
DATA=${DATA:-/tmp/xd}; DEADLINE=${DEADLINE:-560}; W=src/unpwc_svdlo/weights
RUNS=${RUNS:-default lite}; WORKERS=${WORKERS:-14}; DEVICE=${DEVICE:-cuda}
STEPS=${STEPS:-400}; EPOCHS=${EPOCHS:-60}; TEST_METHODS=${TEST_METHODS:-D,L,D@2,L@2,D+adapt,L+adapt}
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
if [ "$DEVICE" = cpu ]; then TESTS=0; else source scripts/gpu_build.sh "$OUT_DIR" || exit 1; fi
role() { python -c "from unpwc_svdlo.data.splits import names; print(','.join(names('cross-domain', '$1')))"; }
TRAIN=${TRAIN_SEQS:-$(role train)}; VAL=${VAL_SEQS:-$(role val)}; TEST=$(role test)
# The legacy streets named in $1 simulated into LEGACY_DATA and linked into DATA (the two
# splits' sequence names do not overlap).
add_legacy() {
  [ -n "$1" ] || return 0
  local root=${LEGACY_DATA:-/tmp/legacy} n
  python scripts/make_sim_data.py "$root" --split legacy --workers "$WORKERS" --only "$1" \
    >> "$OUT_DIR/sim.log" 2>&1 || { tail "$OUT_DIR/sim.log"; exit 1; }
  mkdir -p "$DATA/sequences" "$DATA/poses"
  for n in ${1//,/ }; do
    ln -sfn "$(realpath "$root/sequences/$n")" "$DATA/sequences/$n"
    ln -sf "$(realpath "$root/poses/$n.txt")" "$DATA/poses/$n.txt"
  done
  stamp "legacy streets $1 linked"
}
simulate() {
  python scripts/make_sim_data.py "$DATA" --split cross-domain --workers "$WORKERS" --only "$1" \
    >> "$OUT_DIR/sim.log" 2>&1 || { tail "$OUT_DIR/sim.log"; exit 1; }
  stamp simulated
}
# The fine-tune: each shipped recipe (W/NAME_config.json) with wider motion (speeds up to
# 1.5x through scaling, turns of +-4 deg and pitch of +-1 deg added, pairs one and two frames
# apart), short epochs so that a chunk leaves several to choose from.
SETS=(--set lr=0.00025 --set scale_max=1.5 --set turn_max_deg=4 --set tilt_max_deg=1
      --set 'frame_gaps=[1,2]' --set max_steps_per_epoch="$STEPS" --set epochs="$EPOCHS" --set seed=5
      --set keep_epochs=true --set ema_decay=0.995)
# The sensor-side augmentation of a NAME_aug run (decision 120): up to half of a network
# cloud's points dropped, up to 15 % more of its lowest points, 3 cm of range noise at 20 m,
# the mounting height moved by up to 30 cm.
AUG=(--set dropout_max=0.5 --set drop_lowest_extra_max=0.15 --set range_noise_m=0.03
     --set height_max_m=0.3)

# The CUDA tests started beside the simulation: wait for them and show their summary.
wait_tests() { if [ -n "${tests:-}" ]; then wait "$tests"; tail -n 5 "$OUT_DIR/tests_cuda.log"; fi; }

if [ "$STAGE" = sim ] || [ "$STAGE" = train ]; then
  if [ "${TESTS:-1}" = 1 ]; then
    timeout 300 python -m pytest -q -p no:cacheprovider -m cuda tests > "$OUT_DIR/tests_cuda.log" 2>&1 &
    tests=$!
  fi
  simulate "$TRAIN,$VAL"
  LT=${LEGACY_TRAIN:-}; LV=${LEGACY_VAL:-}
  add_legacy "$(echo "$LT,$LV" | sed 's/^,//; s/,$//')"   # one simulation for both lists
  TRAIN=$TRAIN${LT:+,$LT}; VAL=$VAL${LV:+,$LV}
  if [ "$STAGE" = sim ]; then
    wait_tests
    exit 0
  fi
  budget=$(( DEADLINE - ($(date +%s) - t0) ))
  if [ "$budget" -lt 60 ]; then   # the validation's preprocessing alone takes longer
    echo "only $budget s of DEADLINE=$DEADLINE left after the simulation: not training;" \
      "run the train stage again on this machine (the streets are kept)" >&2
    exit 3
  fi
  stamp "training budget $budget s"
  pids=()
  for n in $RUNS; do
    if [ -f "runs/$n/last.pt" ]; then args=(--resume)
    else
      base=${n%_aug}; extra=(); [ "$base" = "$n" ] || extra=("${AUG[@]}")
      args=(--config "$W/${base}_config.json" "${SETS[@]}" "${extra[@]}" --init "${INIT:-$W}/$base.pt")
    fi
    python -m unpwc_svdlo.train "${args[@]}" --data "$DATA" --train-seqs "$TRAIN" \
      --val-seqs "$VAL" --out "runs/$n" --device "$DEVICE" --time-budget "$budget" \
      --preprocess-cache runs/.preprocessed > "$OUT_DIR/$n.log" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  stamp trained
  for n in $RUNS; do
    grep -E "validation|stopped" "$OUT_DIR/$n.log" | tail -n 6
    python - "$n" "$OUT_DIR" <<'EOF'
import sys
from pathlib import Path
sys.path.insert(0, "scripts")
from eval_sim import export
name, out = sys.argv[1], Path(sys.argv[2])
for e in sorted(Path("runs", name).glob("epoch_*.pt")):
    export(e, out / f"{name}_e{e.stem[len('epoch_'):]}.pt")
EOF
    cp "runs/$n/config.json" "$OUT_DIR/${n}_config.json"; cp "runs/$n/log.jsonl" "$OUT_DIR/${n}_log.jsonl"
  done
  ls -la "$OUT_DIR"
  wait_tests
  exit 0
fi

# STAGE=score
simulate "$VAL,$TEST"
python - "$DATA" "$TEST" > "$OUT_DIR/test_scan_hashes.json" <<'EOF'
import hashlib, json, sys
from pathlib import Path
root = Path(sys.argv[1])
print(json.dumps({n: hashlib.sha256((root / "sequences" / n / "velodyne" / "000000.bin")
                                    .read_bytes()).hexdigest() for n in sys.argv[2].split(",")}))
EOF
CANDS=${CANDS:-.carry/cands}
wargs=(); names=()
for f in "$CANDS"/*.pt; do
  [ -f "$f" ] || continue
  n=$(basename "$f" .pt); wargs+=(--weights "$n=$f"); names+=("$n")
done
runs=${RUNS// /,}
methods=$runs$(printf ',%s' "${names[@]}")
python benchmarks/cross_domain.py "$DATA" "$OUT_DIR/val" --role val --device "$DEVICE" "${wargs[@]}" \
  --methods "$methods" 2>&1 | tail -n 20
stamp "validation scored"
python scripts/choose_xd.py "$OUT_DIR/val/cross_domain.json" --models "$runs" > "$OUT_DIR/chosen.json" || exit 1
cat "$OUT_DIR/chosen.json"
# TEST_METHODS with D and L replaced by the chosen default and lite (a term of a model not
# in RUNS is dropped)
methods=$(python - "$OUT_DIR/chosen.json" "$TEST_METHODS" <<'EOF'
import json, re, sys
chosen = json.load(open(sys.argv[1]))
names = {"D": chosen.get("default", {}).get("method"), "L": chosen.get("lite", {}).get("method")}
terms = []
for t in sys.argv[2].split(","):
    m = re.match(r"[DL](?!\w)", t)
    if m is None:
        terms.append(t)
    elif names[m.group()]:
        terms.append(names[m.group()] + t[1:])
print(",".join(terms))
EOF
)
python benchmarks/cross_domain.py "$DATA" "$OUT_DIR/test" --device "$DEVICE" "${wargs[@]}" \
  --seqs "$TEST" --methods "$methods" 2>&1 | tail -n 20
stamp "test scored"

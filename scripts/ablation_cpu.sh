#!/usr/bin/env bash
# The paper's five-head ablation on the lite backbone, on a CPU: every head trained fresh
# with the same config, seed and number of epochs, one after the other (each run gets the
# whole machine), then all five scored on the simulated test sequences with eval_sim.py and
# summarised in $DIR/summary.json (what docs/results_data/ablation_cpu.json holds).
# Resumable: a head whose runs/ablation/<head>/ holds a finished run is skipped; one that
# was cut off resumes from its last.pt.
#   DATA=sim EPOCHS=2 bash scripts/ablation_cpu.sh   (sim: make_sim_data.py --split legacy)
set -uo pipefail
export PYTHONUNBUFFERED=1
PY=${PY:-python}; DATA=${DATA:-/work/simdata}; EPOCHS=${EPOCHS:-2}; DIR=${DIR:-runs/ablation}
TRAIN=${TRAIN:-00,01,02,03,04,05,06}; VAL=${VAL:-11}; TEST=${TEST:-07,08,09,10}
HEADS=${HEADS:-"mlp svd_po2po svd_po2pl multi_svd multi_svd_refine"}
mkdir -p "$DIR"
for h in $HEADS; do
  run="$DIR/$h"
  if [ -f "$run/done" ]; then echo "$h: done before"; continue; fi
  if [ -f "$run/last.pt" ]; then args=(--resume)
  else args=(--config configs/lite.json --set "model.head=\"$h\""); fi
  echo "[$(date +%T)] training $h"
  $PY -m unpwc_svdlo.train "${args[@]}" --epochs "$EPOCHS" --data "$DATA" \
    --train-seqs "$TRAIN" --val-seqs "$VAL" --out "$run" --device cpu >> "$DIR/$h.log" 2>&1 \
    && touch "$run/done" || { echo "$h: training failed"; tail -n 5 "$DIR/$h.log"; exit 1; }
  grep -E "validation" "$DIR/$h.log" | tail -n "$EPOCHS"
done
echo "[$(date +%T)] scoring on $TEST"
$PY scripts/eval_sim.py "$DATA" --runs $(for h in $HEADS; do echo "$DIR/$h"; done) \
  --seqs "$TEST" --out "$DIR/eval" --device cpu
# One summary: every head's validation by epoch, the epoch its best.pt is from, its test metrics.
$PY - "$DIR" $HEADS <<'PY'
import json, sys
from pathlib import Path
root, heads = Path(sys.argv[1]), sys.argv[2:]
test = json.loads((root / "eval" / "metrics.json").read_text())
runs = {}
for h in heads:
    log = [json.loads(line) for line in (root / h / "log.jsonl").read_text().splitlines()]
    val = [{k: r[k] for k in ("epoch", "step", "t_rel", "r_rel", "best")}
           for r in log if r["event"] == "val"]
    best = [v["epoch"] for v in val if v["best"]]
    runs[h] = {"val": val, "scored_epoch": best[-1] if best else None,
               "test": {k.split("/")[1]: m for k, m in test.items() if k.split("/")[0] == h}}
(root / "summary.json").write_text(json.dumps({"runs": runs}, indent=1))
print(f"wrote {root / 'summary.json'}")
PY

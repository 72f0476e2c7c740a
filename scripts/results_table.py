"""Markdown tables for docs/results.md from scored runs and baselines.

    python scripts/results_table.py MODEL_METRICS.json BASELINES.json [--seqs 07,08,09,10]

MODEL_METRICS: ``{"<run>/<seq>": {"t_rel", "r_rel", ...}}`` (scripts/eval_sim.py);
BASELINES: the same layout with method names (scripts/baselines_sim.py).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

NAMES = {"default": "UnPWC-SVDLO (shipped default, multi-SVD-po2pl w/ refine)",
         "lite": "UnPWC-SVDLO lite (shipped)",
         "lite_cpu": "UnPWC-SVDLO lite (shipped; 50 min of CPU training)",
         "lite+p2pl": "lite + hybrid p2pl refinement (Odometry refine='p2pl')",
         "abl_mlp": "MLP", "abl_svd_po2po": "SVD-po2po", "abl_svd_po2pl": "SVD-po2pl (level 0)",
         "abl_multi_svd": "multi-SVD-po2pl w/o refine",
         "abl_multi_svd_refine": "multi-SVD-po2pl w/ refine",
         "lite_mlp": "lite backbone, MLP head", "lite_svd_po2po": "lite backbone, SVD-po2po",
         "lite_svd_po2pl": "lite backbone, SVD-po2pl (level 0)",
         "lite_multi_svd": "lite backbone, multi-SVD-po2pl w/o refine",
         "lite_amp": "lite backbone, multi-SVD-po2pl w/ refine, bf16 autocast",
         "po2po": "ICP-po2po", "po2pl": "ICP-po2pl", "gicp": "GICP (small_gicp)",
         "kiss_icp": "KISS-ICP (raw scans)", "kiss_icp_u50": "KISS-ICP (lowest 50 % dropped)"}


def table(metrics: dict, names: list[str], seqs: list[str]) -> str:
    head = "| method | " + " | ".join(f"{s} t_rel | {s} r_rel" for s in seqs) + \
        " | mean t_rel | mean r_rel |"
    lines = [head, "|" + " --- |" * (2 * len(seqs) + 3)]
    for n in names:
        cells, ts, rs = [], [], []
        for s in seqs:
            m = metrics.get(f"{n}/{s}")
            if m is None:
                cells += ["", ""]
                continue
            t, r = m["t_rel"], m["r_rel"]
            ts.append(t)
            rs.append(r)
            cells += [f"{t:.2f}", f"{r:.2f}"]
        if not ts:
            continue
        mt = sum(ts) / len(ts) if all(math.isfinite(x) for x in ts) else math.nan
        mr = sum(rs) / len(rs) if all(math.isfinite(x) for x in rs) else math.nan
        lines.append(f"| {NAMES.get(n, n)} | " + " | ".join(cells) + f" | {mt:.3f} | {mr:.3f} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("model", type=Path)
    p.add_argument("baselines", type=Path)
    p.add_argument("--seqs", default="07,08,09,10")
    a = p.parse_args(argv)
    seqs = a.seqs.split(",")
    metrics = json.loads(a.model.read_text()) if a.model.exists() else {}
    if a.baselines.exists():
        metrics.update(json.loads(a.baselines.read_text()))
    runs = sorted({k.split("/")[0] for k in metrics})
    order = [n for n in NAMES if n in runs] + [n for n in runs if n not in NAMES]
    print(table(metrics, order, seqs))


if __name__ == "__main__":
    main()

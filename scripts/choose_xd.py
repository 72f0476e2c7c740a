"""Choose, for each model, the weights with the lowest mean t_rel over the validation
streets of a ``benchmarks/cross_domain.py --role val`` run.

    python scripts/choose_xd.py VAL_DIR/cross_domain.json [--models default,lite] > chosen.json

A method belongs to the model ``default`` when it is ``default`` (the shipped weights) or a
candidate named ``default_...`` (likewise ``lite``); only single-pass, unrefined, unadapted
methods that scored every validation street with a finite t_rel compete. Prints
``{model: {"method", "mean_t_rel", "candidates": {method: mean}}}``.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path


MODELS = ("default", "lite")


def choose(results: dict, models=MODELS) -> dict:
    bad = [m for m in models if m not in MODELS]
    if bad or not models:
        raise SystemExit(f"choose_xd: models must be some of {', '.join(MODELS)}; got {bad or 'none'}")
    rows = defaultdict(dict)
    for key, r in results.items():
        if key.startswith(("_", "real/")) or "/" not in key:
            continue
        method, seq = key.split("/", 1)
        rows[method][seq] = r["t_rel"]
    streets = set().union(*rows.values()) if rows else set()
    chosen = {}
    for model in models:
        means = {m: sum(v.values()) / len(v) for m, v in rows.items()
                 if (m == model or m.startswith(model + "_")) and not set("+@") & set(m)
                 and set(v) == streets and all(math.isfinite(x) for x in v.values())}
        if not means:
            raise SystemExit(f"choose_xd: no {model} weights scored every validation street")
        best = min(means, key=means.get)
        chosen[model] = {"method": best, "mean_t_rel": round(means[best], 4),
                         "candidates": {m: round(v, 4) for m, v in sorted(means.items())}}
    return chosen


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", type=Path)
    p.add_argument("--models", default=",".join(MODELS))
    a = p.parse_args(argv)
    print(json.dumps(choose(json.loads(a.results.read_text()), a.models.split(",")), indent=1))


if __name__ == "__main__":
    main()

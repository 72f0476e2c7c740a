"""``python -m unpwc_svdlo.train``: the same options as ``unpwc-svdlo train``, for torchrun:

    torchrun --nproc_per_node 2 -m unpwc_svdlo.train --config configs/lite.json \\
        --data ROOT --train-seqs 00,01 --val-seqs 07 --out runs/lite
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value   # a bare string


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m unpwc_svdlo.train",
                                description="Train UnPWC-SVDLO without ground truth.")
    p.add_argument("--config", default=None, help="TrainConfig JSON (default: paper defaults, "
                   "or the checkpoint's config with --resume)")
    p.add_argument("--data", required=True, help="dataset root (KITTI layout)")
    p.add_argument("--train-seqs", required=True, help="comma-separated, e.g. 00,01,02")
    p.add_argument("--val-seqs", default="", help="comma-separated, with ground truth")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--epochs", type=int, default=None, help="override config epochs")
    p.add_argument("--time-budget", type=float, default=None,
                   help="seconds; then save last.pt and exit (resume later)")
    p.add_argument("--init", default=None, metavar="WEIGHTS",
                   help="start a new run from these weights (a checkpoint or the shipped "
                   "weights/*.pt, same model config but for the neighbourhood sizes, "
                   "which it warns about), fresh optimiser; not with --resume")
    p.add_argument("--preprocess-cache", default=None, metavar="DIR",
                   help="keep the preprocessed frames in DIR; a later run or chunk on the "
                   "same data and settings reads them instead of preprocessing again")
    p.add_argument("--set", dest="overrides", action="append", type=_override, default=[],
                   metavar="KEY=VALUE", help="config override, e.g. --set batch_size=4 "
                   "--set model.width=0.5 (values parsed as JSON)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from unpwc_svdlo.train import train_main

    try:
        run = train_main(args.config, args.data, args.train_seqs, args.val_seqs, args.out,
                         resume=args.resume, device=args.device, epochs=args.epochs,
                         time_budget=args.time_budget, overrides=dict(args.overrides),
                         init=args.init, preprocess_cache=args.preprocess_cache)
    except (FileNotFoundError, FileExistsError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if os.environ.get("RANK", "0") == "0":
        print(run)
    return 0


if __name__ == "__main__":
    sys.exit(main())

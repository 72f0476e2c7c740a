"""Score trained checkpoints on the simulated test sequences and export shippable weights.

    python scripts/eval_sim.py ROOT --runs runs/default runs/mlp ... --out DIR
        [--seqs 07,08,09,10] [--device cuda] [--export runs/default:default.pt] [--passes N]

For each run folder: its ``best.pt`` (else ``last.pt``) over every test sequence (batches of
10 pairs), the KITTI metric per sequence, the poses (KITTI format, lidar frame) in
``DIR/<run>/<seq>.txt``; all metrics in ``DIR/metrics.json``. ``--export RUN:FILE`` writes
RUN's weights as a float16 state dict with its config (what ``Odometry`` loads; half the
size of float32, see docs/decisions.md); RUN may also be one checkpoint file (a
``keep_epochs`` run's ``epoch_NNN.pt``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def export(run: Path, dest: Path) -> None:
    """RUN's best.pt (else last.pt), or the checkpoint file RUN, as float16 weights: the
    weight average where a last.pt has one (``inference_state``; a run cut by its time
    budget has no best.pt), with the run's whole training configuration, so that
    ``Odometry.adapt`` on the exported file trains with the recipe that made it."""
    from unpwc_svdlo.loading import inference_state
    from unpwc_svdlo.train import load_checkpoint
    ck = load_checkpoint(run if run.is_file() else pick(run))
    state = {k: (v.half() if v.is_floating_point() else v)
             for k, v in inference_state(ck).items()}
    meta = {k: ck[k] for k in ("kind", "epoch", "step", "best_t_rel", "metrics") if k in ck}
    torch.save({"format": 1, "config": ck["config"], "model": state,
                "meta": json.loads(json.dumps(meta, default=float))}, dest)
    print(f"exported {run} -> {dest} ({dest.stat().st_size / 1e6:.1f} MB)", flush=True)


def pick(run: Path) -> Path:
    return run / "best.pt" if (run / "best.pt").exists() else run / "last.pt"


def main(argv=None):
    from unpwc_svdlo.data import open_sequence, write_kitti_poses
    from unpwc_svdlo.data.preprocess import PreprocessConfig
    from unpwc_svdlo.eval import kitti_metrics
    from unpwc_svdlo.model import UnPWCSVDLO
    from unpwc_svdlo.train import load_checkpoint_weights
    from unpwc_svdlo.train.pairs import PreprocessedSequence
    from unpwc_svdlo.train.validate import estimate_trajectory

    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("--runs", nargs="+", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seqs", default="07,08,09,10")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--export", nargs="*", default=[])
    p.add_argument("--passes", type=int, default=1, help="network passes a pair "
                   "(unpwc_svdlo.model.passes; with N > 1 the metrics keys end in /passesN "
                   "and the pose files in _passesN)")
    a = p.parse_args(argv)
    dev = torch.device(a.device)
    metrics_path = a.out / "metrics.json"
    a.out.mkdir(parents=True, exist_ok=True)
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    cache = {}
    for run in a.runs:
        if not pick(run).exists():
            print(f"skip {run}: no checkpoint", flush=True)
            continue
        cfg, state = load_checkpoint_weights(pick(run))
        model = UnPWCSVDLO(cfg).to(dev).eval()
        model.load_state_dict(state)
        for seq in a.seqs.split(","):
            key = (seq, cfg.num_points[0])
            if key not in cache:
                cache[key] = PreprocessedSequence(seq, open_sequence(a.root, seq),
                                                  PreprocessConfig(num_points=cfg.num_points[0]),
                                                  with_loss=False, device=dev)
            pre = cache[key]
            t0 = time.perf_counter()
            est = estimate_trajectory(model, pre, 10, dev, passes=a.passes)
            secs = time.perf_counter() - t0
            gt = np.linalg.inv(pre.poses[0]) @ pre.poses
            m = kitti_metrics(gt, est) if np.all(np.isfinite(est)) else \
                {"t_rel": float("nan"), "r_rel": float("nan"), "error": "non-finite poses"}
            m["network_pairs_per_s"] = (len(pre) - 1) / secs
            m["passes"] = a.passes
            tag = f"passes{a.passes}" if a.passes > 1 else ""
            metrics[f"{run.name}/{seq}" + (f"/{tag}" if tag else "")] = m
            (a.out / run.name).mkdir(exist_ok=True)
            write_kitti_poses(a.out / run.name / f"{seq}{'_' + tag if tag else ''}.txt", est)
            print(run.name, seq, {k: round(v, 4) for k, v in m.items()
                                  if isinstance(v, float)}, flush=True)
        metrics_path.write_text(json.dumps(metrics, indent=1))
    for spec in a.export:
        run, dest = spec.split(":")
        export(Path(run), Path(dest))


if __name__ == "__main__":
    main()

"""Research probe: does averaging each pair's motion with the inverse
of the motion the network finds for the reversed pair lower the error?

    python scripts/probe_bidirectional.py ROOT --weights W.pt --out probe.json
        [--seqs 11,13] [--modes plain,bidir] [--threads 2]

``plain`` is ``Odometry`` (the public API, CPU), the network alone (``refine=None``). ``bidir`` runs the network on
(prev, cur) and on (cur, prev) in one batch and takes the midpoint of the two motions: the
rotation halfway along the geodesic between them, the mean of the translations. It costs
two network passes a frame. Each mode and sequence is scored as ``eval_odometry.py`` scores (the KITTI metric,
frames per second) and written to ``--out`` as it finishes (a rerun skips what is there).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_odometry import score  # noqa: E402


def midpoint(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The (4, 4) motion halfway between motions a and b: rotation a . exp(log(a^T b) / 2),
    translation the mean of theirs."""
    from scipy.spatial.transform import Rotation

    ra = Rotation.from_matrix(a[:3, :3])
    half = Rotation.from_rotvec(0.5 * (ra.inv() * Rotation.from_matrix(b[:3, :3])).as_rotvec())
    m = np.eye(4)
    m[:3, :3] = (ra * half).as_matrix()
    m[:3, 3] = 0.5 * (a[:3, 3] + b[:3, 3])
    return m


def bidirectional(odo):
    """Replace ``odo``'s network call by the two-way one (research only: the estimator's
    ``estimate`` replaced on this instance)."""
    from unpwc_svdlo.estimator import Estimate, degeneracy_score
    from unpwc_svdlo.geometry import to_matrix

    def estimate(prevs, curs):
        n, src, tgt = len(prevs), list(prevs) + list(curs), list(curs) + list(prevs)
        out = odo.model(torch.stack([p.points for p in src]), torch.stack([p.normals for p in src]),
                        torch.stack([c.points for c in tgt]), torch.stack([c.normals for c in tgt]))
        mats = to_matrix(out.R.double(), out.T.double()).cpu().numpy()
        eig = out.eigvals.cpu()
        rows = src[0].points.shape[0]
        return [Estimate(midpoint(np.linalg.inv(mats[j]), mats[n + j]),
                         degeneracy_score(eig[j], rows)) for j in range(n)]

    odo.estimator.estimate = estimate
    return odo


def main(argv=None):
    from unpwc_svdlo import Odometry
    from unpwc_svdlo.data import open_sequence

    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seqs", default="11,13,14,15,16,17,18")
    p.add_argument("--modes", default="plain,bidir")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    results = json.loads(a.out.read_text()) if a.out.exists() else {}
    for mode in a.modes.split(","):
        if mode not in ("plain", "bidir"):
            p.error(f"--modes: unknown mode {mode!r} (plain or bidir)")
        for seq in a.seqs.split(","):
            key = f"{mode}/{seq}"
            if key in results:
                continue
            s = open_sequence(a.root, seq)
            odo = Odometry(weights=a.weights, device="cpu", refine=None)   # the network
            if mode == "bidir":
                bidirectional(odo)
            results[key] = m = score(odo, s)
            a.out.write_text(json.dumps(results, indent=1))
            print(key, round(m["t_rel"], 4), round(m["r_rel"], 4), flush=True)


if __name__ == "__main__":
    main()

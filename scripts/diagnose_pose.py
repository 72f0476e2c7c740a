"""Where a learned model's pose error comes from, on simulated sequences with ground truth.

    python scripts/diagnose_pose.py ROOT --weights W.pt --seqs 00,07 [--every 5] [--threads 2]

For every k-th pair (k, k+1) of each sequence it runs the network on the preprocessed pair and
prints, averaged over the pairs:
- per level, the ratio of the predicted forward (x) translation to the true one, and the
  translation error along x, y, z (metres a frame; the pose maps frame k's points into
  frame k+1, so driving forward is a negative x translation): a ratio below 1 at every
  level is a scale bias (the model under-estimates the motion), not noise;
- per level, the rotation error E = R_level R_true^T as a rotation vector about x, y, z
  (roll, pitch, yaw; signed degrees a frame: a mean away from 0 is a bias, which bends the
  trajectory: yaw sideways, pitch up or down) and its whole angle (degrees);
- the paper's loss (mean |(R s + T - s') . n'| on the loss clouds, the trainer's function)
  at the true pose, at each level's pose, and along the true translation scaled by
  0.9 ... 1.1: where the loss is smallest along that line says whether the objective itself
  is biased (a minimum away from 1) or the model falls short of it; and the loss at the
  true pose turned by -0.1 ... 0.1 degrees about x, y and z (roll, pitch, yaw): how sharply
  the loss sees each rotation;
- with ``--aligned``, each level's translation (its norm, metres) when the source cloud is
  first moved by the true motion, so that the pair shows no motion at all: a level that
  measures the motion answers about 0, one that has learned a constant answers what it
  answers on every pair;
- with ``--iterate N``, level 0's forward ratio after running the network N times, each pass
  on the source moved by the pose composed so far (R = R_n ... R_1, the translations
  composed alike): a model that measures a fixed fraction of whatever motion is left
  converges toward 1, one with a learned constant converges to where the constant and the
  correction balance.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from unpwc_svdlo.geometry import rotation_vector

SCALES = np.round(np.arange(0.90, 1.101, 0.01), 2)
TURNS = np.round(np.arange(-0.10, 0.1001, 0.02), 2)       # degrees about x, y, z


def axis_rotation(axis: int, deg: float) -> np.ndarray:
    """The rotation by ``deg`` degrees about axis 0, 1 or 2 (x, y, z)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """The rotation vector (degrees, about x, y, z) of E = R_est R_true^T, angles below 180."""
    return np.degrees(rotation_vector(torch.from_numpy(R_est @ R_true.T)).numpy())


def main(argv=None):
    from unpwc_svdlo.data import open_sequence, prepare_for_loss
    from unpwc_svdlo.data.preprocess import preprocess
    from unpwc_svdlo.loading import load_weights
    from unpwc_svdlo.model import UnPWCSVDLO
    from unpwc_svdlo.model.passes import iterate_passes
    from unpwc_svdlo.train.config import TrainConfig
    from unpwc_svdlo.train.loss import loss_normals, point_to_plane_residuals

    p = argparse.ArgumentParser()
    p.add_argument("root")
    p.add_argument("--weights", required=True)
    p.add_argument("--config", default=None, help="the TrainConfig JSON whose preprocessing "
                   "to use (default: W's *_config.json beside it)")
    p.add_argument("--seqs", default="07")
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--aligned", action="store_true",
                   help="also run every pair with the source moved by the true motion")
    p.add_argument("--iterate", type=int, default=1,
                   help="passes of the network, each on the source moved by the poses so far")
    a = p.parse_args(argv)
    if a.iterate < 1:
        p.error(f"--iterate must be >= 1, got {a.iterate}")
    if a.threads:
        torch.set_num_threads(a.threads)
    mcfg, state = load_weights(a.weights)
    model = UnPWCSVDLO(mcfg)
    model.load_state_dict(state)                     # load_weights gives float32
    model.eval()
    cfg_path = a.config or a.weights.replace(".pt", "_config.json")
    pc = TrainConfig.load(cfg_path).preprocess
    report = {}
    for name in a.seqs.split(","):
        seq = open_sequence(a.root, name)
        ratio, err, loss_lvl, loss_gt, line, still, moved = {}, {}, {}, [], [], {}, []
        rotvec, angle, turned = {}, {}, []
        passes = [[] for _ in range(a.iterate)]
        for k in range(0, len(seq) - 1, a.every):
            scans = [torch.from_numpy(np.ascontiguousarray(seq[i])) for i in (k, k + 1)]
            (pa, na), (pb, nb) = (preprocess(s, pc) for s in scans)
            qa, qb = (prepare_for_loss(s, pc) for s in scans)
            qn = loss_normals(qb)
            steps = iterate_passes(model, pa[None], na[None], pb[None], nb[None], a.iterate)
            with torch.no_grad():       # pass 1 is the plain call; the others with --iterate
                _, T1, out = next(steps)
                later = [Tc for _, Tc, _ in steps]
            rel = np.linalg.inv(seq.poses[k + 1]) @ seq.poses[k]   # frame k -> frame k+1
            R = torch.tensor(rel[:3, :3], dtype=torch.float32)[None]
            T = torch.tensor(rel[:3, 3], dtype=torch.float32)[None]
            moved.append(float(np.linalg.norm(rel[:3, 3])))

            def loss(Ri, Ti):
                return point_to_plane_residuals(Ri, Ti, qa[None], qb[None], qn[None]).mean().item()

            loss_gt.append(loss(R, T))
            line.append([loss(R, T * float(s)) for s in SCALES])
            turned.append([[loss(torch.tensor(axis_rotation(ax, d) @ rel[:3, :3],
                                              dtype=torch.float32)[None], T) for d in TURNS]
                           for ax in range(3)])
            for Ri, Ti, lv in zip(out.rotations, out.translations, out.levels):
                lv = int(lv)
                ratio.setdefault(lv, []).append(float(Ti[0, 0] / T[0, 0]))
                err.setdefault(lv, []).append((Ti[0] - T[0]).tolist())
                loss_lvl.setdefault(lv, []).append(loss(Ri, Ti))
                vec = rotation_error_deg(Ri[0].double().numpy(), R[0].double().numpy())
                rotvec.setdefault(lv, []).append(vec.tolist())
                angle.setdefault(lv, []).append(float(np.linalg.norm(vec)))
            for n, Tc in enumerate([T1] + later):     # level 0 after each pass
                passes[n].append(float(Tc[0, 0] / T[0, 0]))
            if a.aligned:      # the same pair with no motion left: source moved by the truth
                with torch.no_grad():
                    zero = model((pa @ R[0].T + T[0])[None], (na @ R[0].T)[None], pb[None],
                                 nb[None])
                for Ti, lv in zip(zero.translations, zero.levels):
                    still.setdefault(int(lv), []).append(float(Ti[0].norm()))
        line = np.asarray(line)
        r = {"pairs": len(loss_gt), "loss_at_truth": float(np.mean(loss_gt)),
             "loss_argmin_scale_mean": float(np.mean(SCALES[line.argmin(1)])),
             "loss_by_scale": dict(zip(map(float, SCALES), map(float, line.mean(0)))),
             "loss_by_turn_deg": {ax: dict(zip(map(float, TURNS), map(float, curve)))
                                  for ax, curve in zip("xyz", np.mean(turned, 0))},
             "levels": {lv: {"forward_ratio_mean": float(np.mean(ratio[lv])),
                             "forward_ratio_median": float(np.median(ratio[lv])),
                             "error_xyz_mean": np.mean(err[lv], 0).tolist(),
                             "error_xyz_std": np.std(err[lv], 0).tolist(),
                             "loss": float(np.mean(loss_lvl[lv])),
                             "rotation_error_xyz_deg_mean": np.mean(rotvec[lv], 0).tolist(),
                             "rotation_error_xyz_deg_std": np.std(rotvec[lv], 0).tolist(),
                             "rotation_error_deg_mean": float(np.mean(angle[lv])),
                             **({"translation_norm_aligned": float(np.mean(still[lv]))}
                                if still else {})} for lv in sorted(ratio)},
             "true_translation_norm": float(np.mean(moved))}
        if a.iterate > 1:
            r["level0_forward_ratio_by_pass"] = [float(np.mean(v)) for v in passes]
        report[name] = r
        print(f"sequence {name}: {r['pairs']} pairs; loss at the true pose "
              f"{r['loss_at_truth']:.4f}, smallest along the true translation at scale "
              f"{r['loss_argmin_scale_mean']:.3f} (mean over pairs)")
        print("  loss at the true pose turned by 0.1 deg, relative to it: " + ", ".join(
            f"{ax} {r['loss_by_turn_deg'][ax][0.1] / r['loss_at_truth'] - 1:+.1%}"
            for ax in "xyz"))
        for lv, v in r["levels"].items():
            e = ", ".join(f"{x:+.3f}" for x in v["error_xyz_mean"])
            rm, rs = v["rotation_error_xyz_deg_mean"], v["rotation_error_xyz_deg_std"]
            rv = ", ".join(f"{m:+.3f}+-{sd:.3f}" for m, sd in zip(rm, rs))
            print(f"  level {lv}: forward ratio {v['forward_ratio_mean']:.3f} (median "
                  f"{v['forward_ratio_median']:.3f}), error xyz [{e}] m, rotation error xyz "
                  f"[{rv}] deg (angle {v['rotation_error_deg_mean']:.3f}), loss "
                  f"{v['loss']:.4f}"
                  + (f"; aligned pair: |T| {v['translation_norm_aligned']:.3f} m (true motion"
                     f" {r['true_translation_norm']:.3f} m unaligned, 0 aligned)"
                     if "translation_norm_aligned" in v else ""))
        if a.iterate > 1:
            print("  level 0 forward ratio by pass: " + ", ".join(
                f"{v:.3f}" for v in r["level0_forward_ratio_by_pass"]))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()

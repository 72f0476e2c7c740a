"""The cross-domain benchmark: odometry on data from scene families and sensors that no
training sequence comes from, and on real scans.

    python benchmarks/cross_domain.py ROOT OUT [--methods default,lite,default+p2pl,po2pl,gicp,kiss]
                                               [--seqs NAME,...] [--role test|val]
                                               [--real DIR] [--threads N]
                                               [--device cpu|cuda] [--weights NAME=CKPT]
                                               [--refine-config KEY=VALUE,...]

ROOT holds (or receives: missing sequences are simulated first) the test sequences of the
``cross-domain`` split (``unpwc_svdlo.data.splits``: the held-out family with seen sensors,
seen families with the held-out sensor, both at once, and a tunnel scored apart), each at
least 200 m so that the KITTI metric applies. Every method runs on the same frames:

- ``default``, ``lite``: the shipped networks alone, through ``Odometry`` (what a user gets);
  ``default+p2pl``, ``lite+p2pl``: the hybrid mode (``refine="p2pl"``); ``--weights
  NAME=CKPT`` adds ``NAME`` and ``NAME+p2pl``, a checkpoint of one's own (e.g. a candidate
  for shipping, once chosen on validation data);
- ``NAME@N`` for a learned method: ``N`` network passes a pair (``Odometry(passes=N)``),
  e.g. ``lite@2``, ``default+p2pl@2``;
- ``NAME+deskew`` (also ``NAME+deskew+p2pl``): each scan deskewed first with the
  constant-velocity model (``Odometry(deskew=True)``);
- ``NAME+adapt`` (also ``NAME+adapt+p2pl``, ``NAME+adapt@N``): the network first fine-tuned
  without labels on the very sequence it then runs on (``Odometry.adapt`` at its defaults,
  the unlabeled frames only), what a user can do on their own data; the adaptation's summary
  (steps, seconds, held-back loss before and after) is kept with the result;
- ``po2pl``: frame-to-frame ICP-po2pl; ``gicp``: GICP (small_gicp); ``kiss``: KISS-ICP as
  it runs on KITTI (scan to map, no deskewing; one thread, so that runs repeat exactly);
  all on the CPU.

``--role val`` runs the same methods on the split's validation sequences instead, the data
that weights, epochs and defaults are chosen on (never the test sequences).
``--refine-config max_frames=30,iterations=15`` gives the hybrid rows (``+p2pl``) those
``RefineConfig`` fields instead of its defaults (``kernel=none`` turns the kernel off).

``--real DIR``: a folder of real scans without ground truth (the 22 KITTI scans in
``shared/realdata/kitti_unlabeled_22``: ``.bin`` or ``.bin.xz``, checked against its
``SHA256SUMS`` when there). Every method runs on them too, and the table gives each one's
per-frame disagreement with ICP-po2pl and, where kiss-icp is installed, with KISS-ICP
(the method ``kiss`` itself needs it; mean translation, cm, and rotation,
deg, of ``inv(rel_a) rel_b`` over the frame pairs), with the two classical methods' own
disagreement for scale.

Results go to ``OUT/cross_domain.json`` as each run finishes (a rerun skips what is there)
and the tables to ``OUT/cross_domain.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.util
import json
import lzma
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

CLASSICAL = ("po2pl", "gicp", "kiss")
DEFAULT_METHODS = ("default", "lite", "default+p2pl", "po2pl", "gicp", "kiss")
REAL_REFS = ("kiss", "po2pl")
REF_NAMES = {"kiss": "KISS-ICP", "po2pl": "ICP-po2pl"}


def ensure_test_data(root: Path, names) -> dict:
    """Simulate any missing sequence; returns ``{name: metres}`` from ``root/manifest.json``
    (kept up to date here as make_sim_data.py does)."""
    from unpwc_svdlo.data.splits import split, write_sequence

    specs = split("cross-domain")
    path = root / "manifest.json"
    manifest = json.loads(path.read_text()) if path.exists() else {"split": "cross-domain"}
    entries = manifest.setdefault("sequences", {})
    for name in names:
        entry = write_sequence(root, specs[name])
        if entry is not None:
            entries[name] = entry
            path.write_text(json.dumps(manifest, indent=1, sort_keys=True))
            print(f"simulated {name}: {entry['frames']} frames, {entry['metres']:.0f} m",
                  flush=True)
    return {n: entries.get(n, {}).get("metres") for n in names}


def parse_learned(method: str) -> tuple[str, bool, str | None, int, bool]:
    """``"lite+adapt+deskew+p2pl@2"`` -> ``("lite", True, "p2pl", 2, True)``: the network's
    name, whether it adapts first, the refinement, the passes and whether scans are
    deskewed. ValueError for an unknown or misplaced modifier or a bad pass count."""
    base, passes = split_passes(method)
    name, *mods = base.split("+")
    flags = {}
    for mod in ("adapt", "deskew", "p2pl"):       # each optional, in this order
        flags[mod] = bool(mods) and mods[0] == mod
        mods = mods[1:] if flags[mod] else mods
    if mods:
        raise ValueError(f"{method}: a learned method is NAME[+adapt][+deskew][+p2pl][@N]")
    return name, flags["adapt"], "p2pl" if flags["p2pl"] else None, passes, flags["deskew"]


def split_passes(method: str) -> tuple[str, int]:
    """``"lite@2"`` -> ``("lite", 2)``: a learned method with that many network passes a
    pair (``Odometry(passes=)``); without ``@`` one pass. ValueError for a count that is not
    a whole number of 1 or more."""
    base, at, count = method.partition("@")
    if not at:
        return method, 1
    if not count.isdigit() or int(count) < 1:
        raise ValueError(f"{method}: the passes after @ must be a whole number of 1 or more")
    return base, int(count)


def refine_config(text: str):
    """``--refine-config key=value,...`` -> a :class:`RefineConfig` of those fields (None
    for an empty text); SystemExit naming a field that is not one, or a bad value."""
    from unpwc_svdlo.localmap import parse_refine_config
    try:
        return parse_refine_config(text)
    except ValueError as err:
        sys.exit(f"cross_domain: --refine-config: {err}")


def run_method(method: str, seq, device: str, weights: dict | None = None,
               refine_cfg=None, adapt_check: str | None = None
               ) -> tuple[np.ndarray, float, dict]:
    """Poses (K, 4, 4) in the first frame's lidar frame, frames per second (adaptation
    included) and, for a ``+adapt`` method, what the adaptation did (``adapt_check``:
    :meth:`Odometry.adapt`'s ``check``)."""
    from unpwc_svdlo import Odometry
    from unpwc_svdlo.eval.baselines import run_icp_odometry, run_kiss_icp

    t0 = time.perf_counter()
    info = {}
    if method in CLASSICAL:
        poses = (run_kiss_icp(iter(seq), threads=1)[0] if method == "kiss" else
                 run_icp_odometry(iter(seq), method)[0])
        return poses, len(seq) / (time.perf_counter() - t0), info
    name, adapt, refine, passes, deskew = parse_learned(method)
    kw = {"device": device, "refine": refine, "passes": passes, "deskew": deskew}
    if refine and refine_cfg is not None:
        kw["refine_config"] = refine_cfg
    odo = (Odometry(weights=weights[name], **kw) if name in (weights or {}) else
           Odometry.from_pretrained(name=name, **kw))
    if adapt:
        s = odo.adapt(seq, progress=False, check=adapt_check)
        info = {"adapt": {"steps": s.steps, "seconds": round(s.seconds, 1),
                          "loss_before": round(s.loss_before, 5),
                          "loss_after": round(s.loss_after, 5), "kept": s.kept,
                          **({"check": s.check} if s.check else {})}}
    poses = np.asarray(odo.run(seq, progress=False).poses, dtype=np.float64)
    return poses, len(seq) / (time.perf_counter() - t0), info


def real_scans(folder: Path, work: Path) -> Path:
    """A folder of plain ``.bin`` scans: ``folder`` itself, or its ``velodyne/*.bin.xz``
    decompressed into ``work`` (and checked against ``SHA256SUMS`` when it is there)."""
    xz = sorted((folder / "velodyne").glob("*.bin.xz")) if (folder / "velodyne").is_dir() else []
    if not xz:
        return folder
    work.mkdir(parents=True, exist_ok=True)
    sums = {}
    if (folder / "SHA256SUMS").is_file():
        for line in (folder / "SHA256SUMS").read_text().splitlines():
            digest, name = line.split()
            sums[Path(name).name] = digest
    for f in xz:
        out = work / f.name[:-3]
        if not out.exists():
            data = lzma.decompress(f.read_bytes())
            want = sums.get(out.name)
            if want and hashlib.sha256(data).hexdigest() != want:
                raise ValueError(f"{f}: does not match its SHA256SUMS entry")
            out.write_bytes(data)
    return work


def _md(results: dict, names: list, methods: list, role: str = "test") -> str:
    what = ("test sequences (held-out family and sensor)" if role == "test"
            else "validation sequences (seen families and sensors)")
    lines = [f"## Simulated {what}, t_rel % / r_rel deg/100 m", ""]
    head = "| sequence | metres | " + " | ".join(methods) + " |"
    lines += [head, "|" + " --- |" * (len(methods) + 2)]
    mean = {m: [] for m in methods}
    for n in names:
        cells = []
        for m in methods:
            r = results.get(f"{m}/{n}")
            cells.append(f"{r['t_rel']:.2f} / {r['r_rel']:.2f}" if r else "–")
            if r and not n.startswith("other-"):
                mean[m].append(r["t_rel"])
        metres = next((results[k]["length"] for k in results if k.endswith("/" + n)), None)
        lines.append(f"| {n} | {metres:.0f} | " if metres else f"| {n} | – | ")
        lines[-1] += " | ".join(cells) + " |"
    lines.append("| **mean t_rel, tunnel apart** | | " + " | ".join(
        f"**{np.mean(v):.2f}**" if v else "–" for v in mean.values()) + " |")
    real = {k: v for k, v in results.items() if k.startswith("real/")}
    if real:
        frames = next(iter(real.values())).get("frames", "")
        refs = [r for r in REAL_REFS if any(f"vs_{r}" in v for v in real.values())]
        lines += ["", f"## {frames} real scans: per-frame disagreement, cm / deg", "",
                  "| method | " + " | ".join(f"with {REF_NAMES[r]}" for r in refs) + " |",
                  "| --- |" + " --- |" * len(refs)]
        for m in methods:
            r = real.get(f"real/{m}")
            if r:
                lines.append(f"| {m} | " + " | ".join(
                    f"{r[f'vs_{ref}'][0]:.1f} / {r[f'vs_{ref}'][1]:.3f}" for ref in refs) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    from unpwc_svdlo.data import FolderSequence, open_sequence
    from unpwc_svdlo.data.splits import names as split_names
    from unpwc_svdlo.eval import frame_errors, kitti_metrics

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    p.add_argument("--seqs", default="", help="sequences of the role (default: all, the "
                   "tunnel too; none: only the --real scans)")
    p.add_argument("--role", choices=("test", "val"), default="test",
                   help="test sequences (the default) or the validation ones, to choose on")
    p.add_argument("--real", type=Path, default=None)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--weights", action="append", default=[], metavar="NAME=CKPT")
    p.add_argument("--refine-config", default="", metavar="KEY=VALUE,...",
                   help="the hybrid rows' RefineConfig fields (default: its defaults)")
    p.add_argument("--adapt-check", choices=("none", "hybrid"), default="none",
                   help="the +adapt rows' Odometry.adapt(check=...)")
    a = p.parse_args(argv)
    adapt_check = None if a.adapt_check == "none" else a.adapt_check
    refine_cfg = refine_config(a.refine_config)
    weights = dict(w.split("=", 1) for w in a.weights if "=" in w)
    taken = CLASSICAL + ("default", "lite")
    if len(weights) != len(a.weights) or any(k in taken or "+" in k or "@" in k for k in weights):
        sys.exit("cross_domain: --weights takes NAME=CKPT with a NAME that is not a method")
    methods = a.methods.split(",")
    networks = ("default", "lite") + tuple(weights)
    bad = []
    for m in methods:
        try:
            ok = m in CLASSICAL or parse_learned(m)[0] in networks
        except ValueError:
            ok = False
        if not ok:
            bad.append(m)
    if bad:
        sys.exit(f"cross_domain: unknown methods {bad}; known: {', '.join(CLASSICAL)} and, for "
                 f"a network NAME in {', '.join(networks)}, NAME[+adapt][+deskew][+p2pl][@N] "
                 "(+adapt: fine-tuned on the sequence first; +deskew: scans deskewed; @N: N "
                 "network passes a pair)")
    every = split_names("cross-domain", a.role) + (
        split_names("cross-domain", "other") if a.role == "test" else [])
    names = [] if a.seqs == "none" else a.seqs.split(",") if a.seqs else every
    bad = [n for n in names if n not in every]
    if bad:
        sys.exit(f"cross_domain: unknown {a.role} sequences {bad}; known: {', '.join(every)}")
    if a.real is not None and not a.real.is_dir():
        sys.exit(f"cross_domain: --real {a.real}: no such folder")
    have_kiss = importlib.util.find_spec("kiss_icp") is not None
    if "kiss" in methods and not have_kiss:
        sys.exit("cross_domain: method kiss needs kiss-icp: pip install kiss-icp")
    # Real scans have no ground truth: each method is compared with the classical references
    # available here (KISS-ICP only where kiss-icp is installed).
    refs = [r for r in REAL_REFS if r != "kiss" or have_kiss]
    if a.threads:
        torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "cross_domain.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    # A rerun reuses the rows it finds, so the rows of one folder must all come from the
    # same refinement settings and adaptation check.
    for key, value, flag, asked in (
            ("_refine_config", None if refine_cfg is None else dataclasses.asdict(refine_cfg),
             "--refine-config", a.refine_config or "the defaults"),
            ("_adapt_check", adapt_check, "--adapt-check", a.adapt_check)):
        if results.get(key, value) != value:
            sys.exit(f"cross_domain: {path} holds rows scored with {flag} "
                     f"{results[key] if results[key] is not None else 'none'}, not {asked}: "
                     "score into another folder")
        results[key] = value
    results["_machine"] = f"{platform.processor() or platform.machine()}, torch threads " \
                          f"{torch.get_num_threads()}, device {a.device}"
    ensure_test_data(a.root, names)
    for n in names:
        seq = open_sequence(a.root, n)
        gt = np.linalg.inv(seq.poses[0]) @ seq.poses
        for m in methods:
            key = f"{m}/{n}"
            if key in results:
                continue
            poses, fps, info = run_method(m, seq, a.device, weights, refine_cfg, adapt_check)
            met = kitti_metrics(gt, poses)
            te, re = frame_errors(gt, poses)
            results[key] = {**{k: (round(v, 4) if isinstance(v, float) else v)
                               for k, v in met.items()}, "fps": round(fps, 2),
                            "frame_cm": round(float(te.mean()) * 100, 2),
                            "frame_deg": round(float(re.mean()), 4), **info}
            print(key, f"t_rel {met['t_rel']:.3f} % r_rel {met['r_rel']:.3f}, {fps:.1f} fps",
                  flush=True)
            path.write_text(json.dumps(results, indent=1))
    if a.real is not None:
        seq = FolderSequence(real_scans(a.real, a.out / "real_scans"))
        traj = {}
        for m in sorted(set(methods) | set(refs)):
            key = f"real/{m}"
            if key in results and "poses" in results[key]:
                traj[m] = np.asarray(results[key]["poses"])
                continue
            traj[m], fps, info = run_method(m, seq, a.device, weights, refine_cfg,
                                            adapt_check)
            results[key] = {"poses": traj[m].tolist(), "fps": round(fps, 2), "frames": len(seq),
                            **info}
        for m, poses in traj.items():
            res = results[f"real/{m}"]
            for ref in refs:
                te, re = frame_errors(traj[ref], poses)
                res[f"vs_{ref}"] = [round(float(te.mean()) * 100, 2), round(float(re.mean()), 4)]
        path.write_text(json.dumps(results, indent=1))
    table = _md(results, names, methods, a.role)
    (a.out / "cross_domain.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()

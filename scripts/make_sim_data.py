"""Write a simulated data set (``unpwc_svdlo.data.splits``) in the KITTI odometry layout.

    python scripts/make_sim_data.py ROOT [--split cross-domain|legacy] [--workers N]
                                         [--roles train,val,test,other] [--only NAME,NAME]
                                         [--scans as-split|raw|compensated]

``cross-domain`` (the default) is the randomised simulator's split whose test sequences
come from a scene family and a sensor that training never sees; ``legacy`` is the original
simulator's analogue of KITTI odometry (sequences 00-90) that the shipped weights were
trained on. Every sequence has a fixed seed, so every machine writes the same data.
Sequences already written are kept. Each finished sequence prints a progress line, and
``ROOT/manifest.json`` lists every sequence written so far: its role, seed, scene, sensor,
frames, metres driven and what the simulator drew for it (mounting, traffic, weather).
``--scans raw`` or ``compensated`` writes every sequence's scans that way instead of as the
split draws them (the same seeds, so the same drives): how a method fares on distorted
against motion-compensated scans of the same streets (``docs/results.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

ROLES = ("train", "val", "test", "other")
SCANS = ("as-split", "raw", "compensated")


def share_cores(threads):
    """Give each worker its share of the cores: workers that each take every core fight.
    numpy's OpenBLAS reads its thread count when it loads, which in a worker is after this
    (the parent imports neither numpy nor torch)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch
    torch.set_num_threads(threads)


def one(args):
    """One sequence in a worker: ``(name, manifest entry or None if already written)``."""
    root, spec_dict = args
    from unpwc_svdlo.data.splits import SeqSpec, write_sequence

    spec = SeqSpec(**spec_dict)
    return spec.name, write_sequence(root, spec)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path)
    p.add_argument("--split", default="cross-domain")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--roles", default=",".join(ROLES))
    p.add_argument("--only", default="")
    p.add_argument("--scans", default="as-split", help="as-split (each sequence as the split "
                   "draws it), raw or compensated (every sequence so)")
    a = p.parse_args(argv)
    from unpwc_svdlo.data.splits import SPLITS

    if a.split not in SPLITS:
        sys.exit(f"make_sim_data: unknown split {a.split!r}; known: {', '.join(SPLITS)}")
    if a.workers < 1:
        sys.exit(f"make_sim_data: --workers must be >= 1, got {a.workers}")
    if a.scans not in SCANS:
        sys.exit(f"make_sim_data: --scans must be one of {', '.join(SCANS)}, got {a.scans!r}")
    specs = SPLITS[a.split]
    if a.scans != "as-split":
        specs = {k: dataclasses.replace(v, motion_compensated=a.scans == "compensated")
                 for k, v in specs.items()}
    roles = a.roles.split(",")
    bad = [r for r in roles if r not in ROLES]
    if bad:
        sys.exit(f"make_sim_data: unknown roles {bad}; known: {list(ROLES)}")
    seqs = a.only.split(",") if a.only else [k for k, v in specs.items() if v.role in roles]
    bad = [s for s in seqs if s not in specs]
    if bad:
        sys.exit(f"make_sim_data: unknown sequences {bad} in split {a.split!r}; known: "
                 f"{', '.join(specs)}")
    a.root.mkdir(parents=True, exist_ok=True)
    path = a.root / "manifest.json"
    manifest = json.loads(path.read_text()) if path.exists() else {}
    if manifest.get("split", a.split) != a.split:
        sys.exit(f"make_sim_data: {a.root} holds the {manifest['split']!r} split; write the "
                 f"{a.split!r} split to another folder")
    manifest["split"] = a.split
    entries = manifest.setdefault("sequences", {})
    # A written sequence is kept, so one folder must not be asked for both kinds of scans.
    clash = [s for s in seqs if entries.get(s, {}).get("motion_compensated",
                                                      specs[s].motion_compensated)
             != specs[s].motion_compensated]
    if clash:
        sys.exit(f"make_sim_data: {a.root} holds {clash[0]} with "
                 f"{'compensated' if entries[clash[0]]['motion_compensated'] else 'raw'} scans; "
                 f"write --scans {a.scans} to another folder")
    threads = max(1, (os.cpu_count() or 1) // a.workers)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers, initializer=share_cores, initargs=(threads,)) as ex:
        jobs = [ex.submit(one, (a.root, specs[s].as_dict())) for s in seqs]
        for n, job in enumerate(as_completed(jobs), 1):
            name, entry = job.result()
            if entry is None:
                print(f"[{n}/{len(jobs)}] {name}: already written", flush=True)
                continue
            entries[name] = entry
            path.write_text(json.dumps(manifest, indent=1, sort_keys=True))
            print(f"[{n}/{len(jobs)}] {name}: {entry['frames']} frames, {entry['metres']:.0f} m, "
                  f"{entry['seconds']:.0f} s ({time.perf_counter() - t0:.0f} s in all)",
                  flush=True)


if __name__ == "__main__":
    main()

"""Write the simulated analogue of KITTI odometry used for training and the results.

    python scripts/make_sim_data.py ROOT [--workers N] [--only 07,08]

The split (docs/results.md): sequences 00-06 train (300 frames each), 11 validates (150
frames), 07-10 are held out for testing (400 frames, about 400 m each, so the KITTI metric
has 100-400 m segments). 13 and 14 (150 frames each) are more validation streets, added in
session 8 because one 150 m sequence picked checkpoints poorly (docs/results.md); 15-18
(300 frames each, seeds 1015-1018 as they come, not picked) were added in session 13
because the three 150-frame ones, all driven at about 1.02 m/frame, no longer ranked
checkpoints the way the test sequences do (decision 47). 19-30 (300 frames each, seeds
1019-1030) are more training streets, added in session 16 because the per-frame yaw
error on a training street spread a quarter as much as on an unseen one (decision 52);
31-42 (the same, seeds 1031-1042) were added in session 17 because those twelve had
helped (decision 53); 43-54 (the same, seeds 1043-1054) were added in session 18 for the
next runs (decision 54); 55-66 (the same, seeds 1055-1066) were added in session 20
because each twelve so far had helped more than an epoch on the same streets (decision
56); 67-78 (the same, seeds 1067-1078) were added in session 21 because a second epoch on
the 55 streets no longer helped (decision 57); 79-90 (the same, seeds 1079-1090) were
added in session 23 because the twelve before them had still helped (decision 60). All
are streets; seeds are fixed, so every
machine writes the same data. 12 (200 frames) is a tunnel, for the degeneracy check.
"""

from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

SPLIT = {**{f"{i:02d}": (300, "legacy-street") for i in range(7)},
         **{f"{i:02d}": (400, "legacy-street") for i in range(7, 11)},
         "11": (150, "legacy-street"), "12": (200, "legacy-tunnel"),
         "13": (150, "legacy-street"), "14": (150, "legacy-street"),
         **{f"{i:02d}": (300, "legacy-street") for i in range(15, 91)}}
TRAIN, TEST = [f"{i:02d}" for i in range(7)], ["07", "08", "09", "10"]
TRAIN_MORE = [f"{i:02d}" for i in range(19, 91)]   # sessions 16 (19-30), 17 (31-42), 18 (43-54), 20 (55-66), 21 (67-78), 23 (79-90)
VAL = ["11", "13", "14", "15", "16", "17", "18"]


def share_cores(threads):
    """Each worker's threads: workers that each take every core fight (decision 53). numpy's
    OpenBLAS reads its thread count when it loads, which in a worker is after this (the
    parent imports neither numpy nor torch); workers with more threads than their share
    of the cores ran 1.6x slower (docs/benchmarks.md, benchmarks/sim_threads.sh)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch
    torch.set_num_threads(threads)


def one(args):
    root, seq = args
    from unpwc_svdlo.data.simulate import simulate
    frames, scene = SPLIT[seq]
    done = Path(root) / "sequences" / seq / "velodyne" / f"{frames - 1:06d}.bin"
    if not done.exists():
        simulate(root, seq=seq, frames=frames, seed=1000 + int(seq), scene=scene)
    return seq


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("root", type=Path)
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--only", default="")
    a = p.parse_args(argv)
    seqs = a.only.split(",") if a.only else list(SPLIT)
    bad = [s for s in seqs if s not in SPLIT]
    if bad:
        sys.exit(f"make_sim_data: unknown sequences {bad}; known: {sorted(SPLIT)}")
    threads = max(1, (os.cpu_count() or 1) // a.workers)
    with ProcessPoolExecutor(a.workers, initializer=share_cores, initargs=(threads,)) as ex:
        for seq in ex.map(one, [(a.root, s) for s in seqs]):
            print("simulated", seq, flush=True)


if __name__ == "__main__":
    main()

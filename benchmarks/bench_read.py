"""Reading KITTI ``.bin`` scans: ``read_scan`` against the reader it replaced, alone and in
several threads at once (``Odometry.run``'s preparing threads read a sequence's files).

    python benchmarks/bench_read.py [--scans 32] [--points 118000] [--threads 1,2,4]
                                    [--rounds 5] [--json out.json]

The scans are random points (the reader does not look at their values but for NaN/inf),
written once to a temporary folder and read from the page cache. The peer is the reader
before this release: the file's bytes read, copied into a fresh (N, 4) array and checked
value by value for NaN/inf. Both give the same arrays (checked). Each round times both ways
in turn over every scan, in each thread count; the fastest round of each is kept. Not a
test.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_kernels import cpu_model  # noqa: E402

from unpwc_svdlo.data import read_scan  # noqa: E402


def peer_read(path: Path) -> np.ndarray:
    """The .bin reader before this release: bytes, a fresh (N, 4) copy, a per-value check."""
    pts = np.frombuffer(path.read_bytes(), dtype="<f4").reshape(-1, 4)
    out = np.zeros(pts.shape, dtype=np.float32)
    out[:, :3], out[:, 3] = pts[:, :3], pts[:, 3]
    if (~np.isfinite(out)).any():
        raise ValueError(f"{path}: NaN or inf")
    return out


def timed(read, files, threads: int) -> float:
    """Seconds to read every file, ``threads`` of them at once."""
    t0 = time.perf_counter()
    if threads == 1:
        for f in files:
            read(f)
    else:
        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(read, files))
    return time.perf_counter() - t0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scans", type=int, default=32)
    p.add_argument("--points", type=int, default=118000)
    p.add_argument("--threads", default="1,2,4")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    if args.scans < 1 or args.points < 1 or args.rounds < 1 or min(threads) < 1:
        sys.exit("bench_read: --scans, --points, --rounds and --threads must be >= 1")
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_read_") as tmp:
        files = []
        for i in range(args.scans):
            f = Path(tmp) / f"{i:06d}.bin"
            rng.normal(0, 20, (args.points, 4)).astype("<f4").tofile(f)
            files.append(f)
        for f in files:      # the same arrays, and every file in the page cache
            np.testing.assert_array_equal(read_scan(f), peer_read(f))
        for t in threads:
            best = {"read_scan": np.inf, "peer": np.inf}
            for _ in range(args.rounds):
                best["read_scan"] = min(best["read_scan"], timed(read_scan, files, t))
                best["peer"] = min(best["peer"], timed(peer_read, files, t))
            rows.append(dict(threads=t, scans=args.scans, points=args.points,
                             read_scan_ms=round(1e3 * best["read_scan"] / args.scans, 3),
                             peer_ms=round(1e3 * best["peer"] / args.scans, 3),
                             speedup=round(best["peer"] / best["read_scan"], 2)))
    machine = cpu_model()
    print(f"{machine}; {args.scans} scans of {args.points} points; ms a scan (all threads "
          f"together), fastest of {args.rounds} rounds\n")
    print("| threads | read_scan | peer (before) | speed-up |\n| --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['threads']} | {r['read_scan_ms']} | {r['peer_ms']} | {r['speedup']}x |")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

"""benchmarks/bench_read.py runs end to end on tiny inputs (its figures are not checked;
it checks itself that both readers give the same arrays)."""

import json

import pytest

from script_runs import BENCHMARKS, load_script


def test_bench_read_writes_a_row_per_thread_count(tmp_path):
    out = tmp_path / "r.json"
    load_script("bench_read", BENCHMARKS).main(
        ["--scans", "3", "--points", "500", "--threads", "1,2", "--rounds", "1",
         "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["threads"] for r in rows] == [1, 2]
    assert all(r["read_scan_ms"] > 0 and r["peer_ms"] > 0 for r in rows)


def test_bench_read_refuses_bad_counts():
    with pytest.raises(SystemExit, match="must be >= 1"):
        load_script("bench_read", BENCHMARKS).main(["--threads", "0"])

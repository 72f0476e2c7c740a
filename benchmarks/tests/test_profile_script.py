"""benchmarks/profile_model.py runs end to end on the CPU and writes what it says it writes
(a diagnosis tool: its figures are not checked, its shape is)."""

import json

import pytest

from script_runs import BENCHMARKS, load_script


def load():
    return load_script("profile_model", BENCHMARKS)


def test_profile_model_cpu_writes_ranked_ops(tmp_path, capsys):
    out = tmp_path / "p.json"
    load().main(["--device", "cpu", "--models", "lite", "--batch", "1", "--reps", "1",
                 "--top", "40", "--json", str(out)])
    got = json.loads(out.read_text())
    assert got["device"] == "cpu"
    (row,) = got["rows"]
    assert row["model"] == "lite" and row["batch"] == 1
    assert row["fp32_ms"] > 0 and row["ms_per_pair"] == pytest.approx(row["fp32_ms"], rel=1e-2)
    ops = [r["op"] for r in row["top"]]
    assert "unpwc_svdlo::knn" in ops          # our kernels show up by name
    cpu = [r["self_cpu_us"] for r in row["top"]]
    assert cpu == sorted(cpu, reverse=True)   # ranked by their own time
    assert "bf16_ms" in row or "bf16_error" in row
    assert "== lite: batch 1" in capsys.readouterr().out


def test_profile_model_rejects_bad_counts():
    with pytest.raises(SystemExit):
        load().main(["--device", "cpu", "--batch", "0"])

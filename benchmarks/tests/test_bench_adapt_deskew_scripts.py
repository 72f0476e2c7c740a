"""benchmarks/bench_adapt.py and benchmarks/bench_deskew.py run end to end on the CPU on tiny
inputs and write their rows (benchmarks: their figures are not checked)."""

import json

import pytest

from script_runs import BENCHMARKS, load_script
from unpwc_svdlo.odometry import WEIGHTS_DIR
from unpwc_svdlo.train import TrainConfig

pytestmark = pytest.mark.skipif(not (WEIGHTS_DIR / "lite.pt").is_file(),
                                reason="lite.pt not shipped")


def test_bench_adapt_measures_and_extrapolates(tmp_path, capsys):
    out = tmp_path / "a.json"
    load_script("bench_adapt", BENCHMARKS).main(
        ["--model", "lite", "--frames", "6", "--azimuth-steps", "128", "--threads", "1",
         "--sim-dir", str(tmp_path / "sim"), "--json", str(out)])
    row = json.loads(out.read_text())
    recipe = TrainConfig.load(WEIGHTS_DIR / "lite_config.json")
    train = sum(6 - g for g in recipe.frame_gaps) - 1      # the recipe's pairs, one held back
    assert row["frames"] == 6 and row["steps"] == 5 and row["batch"] == min(recipe.batch_size, train)
    assert row["seconds"] >= row["preprocess_s"] > 0 and row["s_per_step"] > 0
    assert "extrapolated linearly from 6 frames" in row["target_note"]
    assert row["target_estimate_s"] == pytest.approx(row["seconds"] * 200 / 6, rel=1e-3)
    assert "held-back loss" in capsys.readouterr().out


def test_bench_adapt_profile_is_for_cuda_and_counts_steps():
    mod = load_script("bench_adapt", BENCHMARKS)
    for bad in (["--profile", "-1"], ["--profile", "3", "--device", "cpu"]):
        with pytest.raises(SystemExit, match="--profile takes a number of steps"):
            mod.main(bad)


def test_bench_deskew_runs_the_three_ways(tmp_path):
    out = tmp_path / "d.json"
    load_script("bench_deskew", BENCHMARKS).main(
        ["--models", "lite", "--frames", "4", "--azimuth-steps", "128", "--seeds", "3",
         "--threads", "1", "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["scans"] for r in rows] == ["raw", "raw, deskewed", "compensated"]
    assert all(r["deskew_ms"] > 0 and r["frame_error_cm"] >= 0 for r in rows)

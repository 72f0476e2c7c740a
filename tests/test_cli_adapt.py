"""``unpwc-svdlo adapt`` and run's --passes, --deskew and --refine-deskew, through typer's
CliRunner on a tiny network and short simulated sequences."""

import json

import pytest

from cli_helpers import TINY, failed, invoke, write_tiny
import unpwc_svdlo.odometry as odometry
from unpwc_svdlo.data import simulate
from unpwc_svdlo.loading import load_weights
from unpwc_svdlo.model import ModelConfig





@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    return write_tiny(path)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=7, seed=1, scene="urban", azimuth_steps=96)
    simulate(out, seq="01", frames=3, seed=2, scene="urban", azimuth_steps=96)
    return out


def test_adapt_writes_a_checkpoint_and_a_log_that_run_takes(tiny, root, tmp_path):
    out = tmp_path / "adapted"
    r = invoke("adapt", "--data", root, "--seq", "00", "--out", out, "--weights", tiny,
               "--steps", 2, "--device", "cpu", "--no-progress")
    assert r.exit_code == 0, r.output
    assert "2 steps in" in r.output and "held-back loss" in r.output
    log = json.loads((out / "adapt_log.json").read_text())
    assert log["command"] == "adapt" and log["weights"] == str(tiny)
    assert log["summary"]["steps"] == 2 and log["summary"]["frames"] == 7
    assert log["summary"]["train_pairs"] + log["summary"]["held_pairs"] == 6
    cfg, _ = load_weights(out / "adapted.pt")
    assert cfg == ModelConfig(**TINY)
    r = invoke("run", "--scans", root / "sequences" / "00" / "velodyne", "--out",
               tmp_path / "res", "--weights", out / "adapted.pt", "--device", "cpu",
               "--passes", 2, "--deskew", "--no-progress")
    assert r.exit_code == 0, r.output
    run_cfg = json.loads((tmp_path / "res" / "velodyne_config.json").read_text())
    assert run_cfg["passes"] == 2 and run_cfg["deskew"] is True
    assert run_cfg["weights"] == str(out / "adapted.pt")


def test_adapt_time_budget_and_scans_folder(tiny, root, tmp_path):
    r = invoke("adapt", "--scans", root / "sequences" / "00" / "velodyne", "--out", tmp_path,
               "--weights", tiny, "--time-budget", 0, "--device", "cpu", "--no-progress")
    assert r.exit_code == 0, r.output
    assert "0 steps" in r.output and "no step taken" in r.output
    assert (tmp_path / "adapted.pt").is_file()


def test_adapt_reports_bad_input_in_one_line(tiny, root, tmp_path):
    failed(invoke("adapt", "--out", tmp_path, "--weights", tiny), "error: adapt:",
           "--data ROOT --seq NAME", "--scans FOLDER")
    failed(invoke("adapt", "--data", root, "--seq", "01", "--out", tmp_path / "a",
                  "--weights", tiny, "--device", "cpu", "--no-progress"),
           "3 frames given", "at least 6")
    failed(invoke("adapt", "--data", root, "--seq", "00", "--out", tmp_path / "b",
                  "--weights", tmp_path / "missing.pt"), "--weights", "no such checkpoint")
    failed(invoke("adapt", "--data", root, "--seq", "00", "--out", tmp_path / "c",
                  "--weights", tiny, "--lite"), "--lite")
    assert not (tmp_path / "a").exists() or not (tmp_path / "a" / "adapted.pt").exists()


def test_adapt_never_writes_into_the_shipped_weights_folder(tiny, root):
    folder = odometry.WEIGHTS_DIR
    before = sorted(p.name for p in folder.iterdir())
    line = failed(invoke("adapt", "--data", root, "--seq", "00", "--out", folder,
                         "--weights", tiny, "--device", "cpu", "--no-progress"),
                  "shipped weights folder", "never written")
    assert "--out" in line
    assert sorted(p.name for p in folder.iterdir()) == before


def test_run_refuses_bad_passes(tiny, root, tmp_path):
    r = invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--weights", tiny,
               "--passes", 0)
    assert r.exit_code == 2 and "passes" in r.output.lower()


def test_run_refine_deskew_reaches_the_hybrid_refinement(tiny, root, tmp_path):
    """``run --refine-deskew`` runs the hybrid mode with ``RefineConfig(deskew=True)`` (the
    scans themselves stay raw) and says so in NAME_config.json; with ``--refine none`` or
    with ``--deskew`` it is refused in one line, before anything is written."""
    velo = root / "sequences" / "00" / "velodyne"
    r = invoke("run", "--scans", velo, "--out", tmp_path / "res", "--weights", tiny,
               "--device", "cpu", "--refine", "p2pl", "--refine-deskew", "--no-progress")
    assert r.exit_code == 0, r.output
    run_cfg = json.loads((tmp_path / "res" / "velodyne_config.json").read_text())
    assert run_cfg["deskew"] is False and run_cfg["refine_config"]["deskew"] is True
    failed(invoke("run", "--scans", velo, "--out", tmp_path / "a", "--weights", tiny,
                  "--refine", "none", "--refine-deskew"), "--refine-deskew", "--refine p2pl")
    failed(invoke("run", "--scans", velo, "--out", tmp_path / "b", "--weights", tiny,
                  "--deskew", "--refine-deskew"), "one of them")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_adapt_check_hybrid_is_logged_and_bad_values_refused(tiny, root, tmp_path):
    """``adapt --check hybrid`` scores the network alone against the hybrid mode's
    trajectory before and after and logs the verdict; another value is a usage error."""
    out = tmp_path / "adapted"
    r = invoke("adapt", "--data", root, "--seq", "00", "--out", out, "--weights", tiny,
               "--steps", 2, "--device", "cpu", "--check", "hybrid", "--no-progress")
    assert r.exit_code == 0, r.output
    check = json.loads((out / "adapt_log.json").read_text())["summary"]["check"]
    assert check["metric"] == "t_rel" and isinstance(check["passed"], bool)
    assert "t_rel from the hybrid mode's trajectory" in r.output
    r = invoke("adapt", "--data", root, "--seq", "00", "--out", tmp_path / "x", "--weights",
               tiny, "--check", "icp")
    assert r.exit_code == 2 and "check must be none or hybrid" in r.output
    assert not (tmp_path / "x").exists()

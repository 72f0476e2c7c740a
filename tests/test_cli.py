"""The ``unpwc-svdlo`` command through typer's CliRunner, on tiny models and short simulated
sequences: outputs and their conventions, the wiring of each command, and error messages."""

import importlib.util
import json
import shutil
import sys

import numpy as np
import pytest
import torch

from cli_helpers import TINY, failed, invoke
import unpwc_svdlo.cli as cli
import unpwc_svdlo.odometry as odometry
from unpwc_svdlo.data import (KittiSequence, lidar_to_cam, read_kitti_poses, read_tum_poses,
                              simulate, write_kitti_poses, write_tum_poses)
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO





@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """A folder standing in for the shipped weights: a randomly initialised tiny network
    saved as ``default.pt``."""
    folder = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    cfg = ModelConfig(**TINY)
    torch.save({"config": {"model": cfg.to_dict()}, "model": UnPWCSVDLO(cfg).state_dict()},
               folder / "default.pt")
    return folder


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=6, seed=3, scene="legacy-street")
    return out


def test_version_says_whether_cuda_kernels_are_built():
    r = invoke("--version")
    assert r.exit_code == 0 and "unpwc-svdlo" in r.output and "CUDA" in r.output


def test_simulate_then_baseline_follow_the_conventions(tmp_path):
    r = invoke("simulate", "--out", tmp_path / "root", "--seq", "03", "--frames", 5,
               "--seed", 2)
    assert r.exit_code == 0, r.output
    seq = KittiSequence(tmp_path / "root", "03")
    assert len(seq) == 5
    r = invoke("simulate", "--out", tmp_path / "two", "--seq", "03", "--frames", 5,
               "--seed", 2, "--workers", 2)                 # frames cast in 2 processes
    assert r.exit_code == 0, r.output
    two = KittiSequence(tmp_path / "two", "03")
    assert len(two) == 5 and all(np.array_equal(a, b) for a, b in zip(seq.scans(), two.scans()))
    r = invoke("baseline", "--method", "po2pl", "--data", tmp_path / "root", "--seq", "3",
               "--out", tmp_path / "out")                      # 3 means sequence 03
    assert r.exit_code == 0, r.output
    est_cam = read_kitti_poses(tmp_path / "out" / "03.txt")
    assert est_cam.shape == (5, 4, 4)
    np.testing.assert_allclose(est_cam[0], np.eye(4), atol=1e-9)   # cam0 frame of frame 0
    m = json.loads((tmp_path / "out" / "03_metrics.json").read_text())
    assert {"t_rel", "r_rel", "frames", "fps"} <= set(m) and m["frames"] == 5
    stamps, est_lidar = read_tum_poses(tmp_path / "out" / "03_tum.txt")
    np.testing.assert_allclose(stamps, seq.timestamps, atol=1e-6)
    np.testing.assert_allclose(lidar_to_cam(est_lidar, seq.Tr), est_cam, atol=1e-6)
    cfg = json.loads((tmp_path / "out" / "03_config.json").read_text())
    assert cfg["method"] == "po2pl" and cfg["settings"]["voxel_size"] == 0.3
    assert (tmp_path / "out" / "03.png").stat().st_size > 0


def test_kiss_icp_baseline(root, tmp_path):
    pytest.importorskip("kiss_icp")
    r = invoke("baseline", "--method", "kiss_icp", "--data", root, "--seq", "00",
               "--out", tmp_path, "--no-progress")
    assert r.exit_code == 0, r.output
    assert read_kitti_poses(tmp_path / "00.txt").shape == (6, 4, 4)
    m = json.loads((tmp_path / "00_metrics.json").read_text())
    # Only the wiring: like ICP-po2po, KISS-ICP's point-to-point ICP stalls on the simulated
    # streets (docs/results.md), so no accuracy is asserted.
    assert m["frames"] == 6 and np.isfinite(m["t_rel"])
    assert json.loads((tmp_path / "00_config.json").read_text())["method"] == "kiss_icp"


def test_kiss_icp_baseline_without_the_package(root, tmp_path, monkeypatch):
    for name in ("kiss_icp", "kiss_icp.config", "kiss_icp.kiss_icp"):
        monkeypatch.setitem(sys.modules, name, None)    # import kiss_icp... -> ImportError
    r = invoke("baseline", "--method", "kiss_icp", "--data", root, "--seq", "00",
               "--out", tmp_path)
    failed(r, "kiss-icp", "pip install kiss-icp")


def test_demo_writes_poses_plot_metrics_and_config(weights, tmp_path, monkeypatch):
    """The default mode beside ICP-po2pl (and KISS-ICP when installed) on the same frames:
    one table row, one pose file and one entry in demo_metrics.json a method."""
    monkeypatch.setattr(odometry, "WEIGHTS_DIR", weights)
    out = tmp_path / "demo"
    threads = torch.get_num_threads()
    r = invoke("demo", "--out", out, "--frames", 8, "--seed", 1, "--device", "cpu")
    assert r.exit_code == 0, r.output
    assert torch.get_num_threads() == threads           # the demo's one thread was undone
    assert "t_rel" in r.output and "r_rel" in r.output and "frames/s" in r.output
    kiss = importlib.util.find_spec("kiss_icp") is not None
    rows = {"UnPWC-SVDLO default + p2pl", "ICP-po2pl (frame to frame)"} | \
        ({"KISS-ICP"} if kiss else set())
    table = [ln for ln in r.output.splitlines() if ln.split("  ")[0].strip() in rows]
    assert len(table) == len(rows), r.output
    for line in table:                    # t_rel, r_rel, cm, deg, frames/s
        assert all(np.isfinite(float(v)) for v in line.split()[-5:]), line
    est_cam, gt_cam = read_kitti_poses(out / "demo.txt"), read_kitti_poses(out / "demo_gt.txt")
    assert est_cam.shape == gt_cam.shape == (8, 4, 4)
    np.testing.assert_allclose(est_cam[0], np.eye(4), atol=1e-9)
    stamps, _ = read_tum_poses(out / "demo_tum.txt")
    np.testing.assert_allclose(stamps, np.arange(8) / 10.0, atol=1e-9)
    m = json.loads((out / "demo_metrics.json").read_text())
    assert m["frames"] == 8 and np.isfinite(m["t_rel"]) and m["fps"] > 0
    assert m["mode"] == "frame_to_frame" and "under 100 m" in r.output
    cfg = json.loads((out / "demo_config.json").read_text())
    assert cfg["model"]["num_points"] == TINY["num_points"] and cfg["device"] == "cpu"
    assert cfg["simulator"]["seed"] == 1 and cfg["weights"] == "shipped default"
    assert cfg["simulator"]["scene"] == "suburban" and cfg["refine"] == "p2pl"  # the default
    assert cfg["threads"] == 1
    assert (out / "demo.png").read_bytes()[:4] == b"\x89PNG"
    assert set(m["methods"]) == {"ours", "po2pl"} | ({"kiss_icp"} if kiss else set())
    for key, row in m["methods"].items():
        assert {"t_rel", "r_rel", "frame_error_cm", "frame_error_deg", "fps"} <= set(row)
        assert row["frame_error_cm"] >= 0 and row["fps"] > 0
        if key != "ours":
            assert read_kitti_poses(out / f"demo_{key}.txt").shape == (8, 4, 4)
    assert m["methods"]["ours"]["t_rel"] == m["t_rel"]


def test_demo_without_shipped_weights_says_so_in_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(odometry, "WEIGHTS_DIR", tmp_path / "none")
    r = invoke("demo", "--out", tmp_path / "d", "--frames", 3, "--device", "cpu")
    line = failed(r, "shipped weights are not installed", "default.pt", "lite.pt",
                  "--weights")
    assert "Traceback" not in r.output and line.count("error") == 1
    monkeypatch.setattr(odometry, "WEIGHTS_DIR", tmp_path)
    failed(invoke("demo", "--lite", "--frames", 3, "--device", "cpu"), "lite.pt is missing")
    assert not (tmp_path / "d").exists()


def test_demo_takes_the_lite_weights_when_only_those_are_shipped(weights, tmp_path,
                                                                 monkeypatch):
    shutil.copy(weights / "default.pt", tmp_path / "lite.pt")
    monkeypatch.setattr(odometry, "WEIGHTS_DIR", tmp_path)
    r = invoke("demo", "--out", tmp_path / "d", "--frames", 3, "--device", "cpu",
               "--no-progress")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "d" / "demo_config.json").read_text())["weights"] == \
        "shipped lite"
    assert "--no-lite" in r.output       # on a CPU: lite picked, the other model named


def test_demo_modes_and_models_are_one_flag_away(weights, tmp_path, monkeypatch):
    """--refine none: the network alone; --no-lite: the default model on a CPU too;
    without kiss-icp the table leaves KISS-ICP out and says why."""
    shutil.copy(weights / "default.pt", tmp_path / "default.pt")
    shutil.copy(weights / "default.pt", tmp_path / "lite.pt")
    monkeypatch.setattr(odometry, "WEIGHTS_DIR", tmp_path)
    for name in ("kiss_icp", "kiss_icp.config", "kiss_icp.kiss_icp"):
        monkeypatch.setitem(sys.modules, name, None)    # import kiss_icp... -> ImportError
    r = invoke("demo", "--out", tmp_path / "d", "--frames", 3, "--seed", 1, "--device", "cpu",
               "--refine", "none", "--no-lite", "--threads", 2, "--no-progress")
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "d" / "demo_config.json").read_text())
    assert cfg["weights"] == "shipped default" and cfg["refine"] is None
    assert cfg["threads"] == 2
    assert "UnPWC-SVDLO default (network alone)" in r.output
    assert "KISS-ICP left out" in r.output and "pip install kiss-icp" in r.output
    m = json.loads((tmp_path / "d" / "demo_metrics.json").read_text())
    assert set(m["methods"]) == {"ours", "po2pl"}


def test_run_takes_the_default_mode_and_the_network_alone_one_flag_away(weights, root,
                                                                        tmp_path):
    for flags, want in (((), odometry.DEFAULT_REFINE), (("--refine", "none"), None)):
        r = invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--device",
                   "cpu", "--weights", weights / "default.pt", "--no-progress", *flags)
        assert r.exit_code == 0, r.output
        assert json.loads((tmp_path / "00_config.json").read_text())["refine"] == want
    assert odometry.DEFAULT_REFINE == "p2pl"


def test_run_on_a_kitti_layout(weights, root, tmp_path):
    seq = KittiSequence(root, "00")
    r = invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--device", "cpu",
               "--weights", weights / "default.pt", "--refine", "p2pl", "--no-progress")
    assert r.exit_code == 0, r.output
    assert "6 frames" in r.output and "t_rel" in r.output
    est_cam = read_kitti_poses(tmp_path / "00.txt")
    stamps, est_lidar = read_tum_poses(tmp_path / "00_tum.txt")
    np.testing.assert_allclose(est_cam[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(lidar_to_cam(est_lidar, seq.Tr), est_cam, atol=1e-6)
    np.testing.assert_allclose(stamps, seq.timestamps, atol=1e-6)
    m = json.loads((tmp_path / "00_metrics.json").read_text())
    assert m["frames"] == 6 and {"t_rel", "r_rel", "ate", "fps", "fps_wall"} <= set(m)
    cfg = json.loads((tmp_path / "00_config.json").read_text())
    assert cfg["refine"] == "p2pl" and cfg["refine_config"]["max_frames"] > 0
    assert cfg["weights"].endswith("default.pt") and cfg["preprocess"]["num_points"] == 256


def test_run_on_a_folder_of_scans_without_ground_truth(weights, root, tmp_path, monkeypatch):
    scans = tmp_path / "drive"
    scans.mkdir()
    for f in sorted((root / "sequences" / "00" / "velodyne").glob("*.bin"))[:3]:
        shutil.copy(f, scans / f.name)
    monkeypatch.setattr(odometry, "WEIGHTS_DIR", weights)
    r = invoke("run", "--scans", scans, "--out", tmp_path / "out", "--device", "cpu",
               "--batch-size", 2)
    assert r.exit_code == 0, r.output
    assert "no ground truth" in r.output
    assert json.loads((tmp_path / "out" / "drive_config.json").read_text())["batch_size"] == 2
    assert read_kitti_poses(tmp_path / "out" / "drive.txt").shape == (3, 4, 4)
    assert not (tmp_path / "out" / "drive_metrics.json").exists()
    assert (tmp_path / "out" / "drive.png").is_file()


def test_run_reports_bad_input(weights, root, tmp_path):
    ckpt = weights / "default.pt"
    failed(invoke("run", "--data", tmp_path / "nowhere", "--seq", "00", "--out", tmp_path),
           "--data", "nowhere", "no such folder")
    failed(invoke("run", "--data", root, "--seq", "42", "--out", tmp_path, "--weights", ckpt),
           "unknown sequence '42'", "found: 00")
    failed(invoke("run", "--out", tmp_path), "exactly one input: --data ROOT --seq NAME",
           "--scans", "--bag", "--pcap")
    failed(invoke("run", "--data", root, "--seq", "00", "--scans", root, "--out", tmp_path),
           "exactly one input", "(got --data and --scans)")
    failed(invoke("run", "--scans", tmp_path / "none", "--out", tmp_path), "--scans",
           "no such folder")
    failed(invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--weights",
                  tmp_path / "x.pt"), "--weights", "x.pt", "no such checkpoint")
    (tmp_path / "bad.pt").write_text("not a checkpoint")
    failed(invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--weights",
                  tmp_path / "bad.pt"), "bad.pt", "is not a unpwc_svdlo checkpoint")
    (tmp_path / "empty").mkdir()
    failed(invoke("run", "--scans", tmp_path / "empty", "--out", tmp_path, "--weights", ckpt),
           "no scans")
    r = invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--device", "tpu")
    assert r.exit_code == 2 and "device must be auto, cpu, cuda" in r.output
    r = invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--refine", "icp")
    assert r.exit_code == 2 and "refine must be p2pl" in r.output
    if not torch.cuda.is_available():
        failed(invoke("run", "--data", root, "--seq", "00", "--out", tmp_path, "--weights",
                      ckpt, "--device", "cuda"), "CUDA")


def _poses(k=130, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (k, 1, 1))
    for i in range(1, k):
        step = np.eye(4)
        a = rng.normal(0, 0.02)
        step[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        step[:3, 3] = [1.0 + rng.normal(0, 0.1), rng.normal(0, 0.05), 0.0]
        poses[i] = poses[i - 1] @ step
    return poses


def test_eval_of_identical_files_is_zero(tmp_path):
    poses = _poses()
    write_kitti_poses(tmp_path / "gt.txt", poses)
    write_kitti_poses(tmp_path / "est.txt", poses)
    r = invoke("eval", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt",
               "--json", tmp_path / "m" / "m.json")
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "m" / "m.json").read_text())
    assert m["t_rel"] == pytest.approx(0, abs=1e-6) and m["ate"] == pytest.approx(0, abs=1e-6)
    assert m["r_rel"] == pytest.approx(0, abs=1e-3) and m["frames"] == 130
    assert m["mode"] == "kitti"
    assert "t_rel 0.000 %" in r.output


def test_eval_tum_matches_timestamps(tmp_path):
    poses = _poses()
    stamps = 100.0 + 0.1 * np.arange(130)
    write_tum_poses(tmp_path / "gt.txt", stamps, poses)
    # Every other frame, time-shifted by 2 ms, in another world frame: still error 0.
    shift = np.eye(4)
    shift[:3, 3] = [5.0, -2.0, 1.0]
    write_tum_poses(tmp_path / "est.txt", stamps[::2] + 0.002, shift @ poses[::2])
    r = invoke("eval", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt",
               "--format", "tum", "--json", tmp_path / "m.json")
    assert r.exit_code == 0, r.output
    assert "65 of 65 poses matched" in r.output
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["frames"] == 65 and m["t_rel"] == pytest.approx(0, abs=1e-6)
    failed(invoke("eval", "--gt", tmp_path / "gt.txt", "--est", tmp_path / "est.txt",
                  "--format", "tum", "--max-dt", "0.001"), "only 0 of 65", "--max-dt")


def test_eval_reports_bad_pose_files(tmp_path):
    poses = _poses()
    write_kitti_poses(tmp_path / "gt.txt", poses)
    write_kitti_poses(tmp_path / "short.txt", poses[:10])
    gt = tmp_path / "gt.txt"
    failed(invoke("eval", "--gt", gt, "--est", tmp_path / "nope.txt"), "--est", "nope.txt")
    failed(invoke("eval", "--gt", gt, "--est", tmp_path / "short.txt"),
           "holds 130 poses", "holds 10")
    (tmp_path / "bad.txt").write_text("1 2 3 4 5 6 7 8 9 10 11\n")
    failed(invoke("eval", "--gt", gt, "--est", tmp_path / "bad.txt"), "bad.txt", "line 1",
           "expected 12")
    (tmp_path / "nan.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 nan\n" * 130)
    failed(invoke("eval", "--gt", gt, "--est", tmp_path / "nan.txt"), "nan.txt", "NaN")
    failed(invoke("eval", "--gt", gt, "--est", gt, "--format", "tum"), "gt.txt", "expected 8")
    r = invoke("eval", "--gt", gt, "--est", gt, "--format", "euroc")
    assert r.exit_code == 2 and "format must be kitti or tum" in r.output


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "tiny.json"
    path.write_text(json.dumps({"model": TINY, "batch_size": 2, "log_interval": 1,
                                "epochs": 5, "preprocess": {"ransac_sample": 1024}}))
    return path


def test_train_wires_train_main(root, tiny_config, tmp_path):
    out = tmp_path / "run"
    r = invoke("train", "--config", tiny_config, "--data", root, "--train-seqs", "00",
               "--val-seqs", "00", "--out", out, "--device", "cpu", "--epochs", 1,
               "--set", "lr=0.0005", "--preprocess-cache", tmp_path / "cache")
    assert r.exit_code == 0, r.output
    assert "run folder" in r.output and "last validation: t_rel" in r.output
    assert len(list((tmp_path / "cache").glob("00-*.pt"))) == 2   # training and validation
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["epochs"] == 1 and cfg["lr"] == 0.0005 and cfg["model"]["width"] == 0.125
    assert (out / "last.pt").is_file() and (out / "best.pt").is_file()
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in log if r["event"] == "train"]
    assert steps and steps[0] == 1 and [r["event"] for r in log].count("val") == 1
    # The folder now holds a run: a second fresh run is refused, with the way out named.
    failed(invoke("train", "--config", tiny_config, "--data", root, "--train-seqs", "00",
                  "--out", out, "--device", "cpu"), "already holds a training run",
           "--resume")
    # Its checkpoint runs through `run --weights`.
    r = invoke("run", "--data", root, "--seq", "00", "--out", tmp_path / "res",
               "--weights", out / "best.pt", "--config", out / "config.json",
               "--device", "cpu", "--no-progress")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "res" / "00_metrics.json").read_text())["frames"] == 6


def test_train_reports_bad_input(root, tiny_config, tmp_path):
    base = ["train", "--data", root, "--out", tmp_path / "r", "--device", "cpu"]
    failed(invoke(*base, "--train-seqs", "99", "--config", tiny_config),
           "training sequence '99' not found")
    failed(invoke("train", "--data", tmp_path / "no", "--train-seqs", "00", "--out", tmp_path),
           "--data", "no such folder")
    failed(invoke(*base, "--train-seqs", "00", "--config", tmp_path / "none.json"),
           "--config", "none.json")
    failed(invoke(*base, "--train-seqs", "00", "--config", tiny_config, "--set", "wings=2"),
           "unknown keys", "wings")
    failed(invoke(*base, "--train-seqs", "00", "--resume"), "no checkpoint", "last.pt")
    r = invoke(*base, "--train-seqs", "00", "--set", "novalue")
    assert r.exit_code == 2 and "KEY=VALUE" in r.output


def test_bench_runs_the_checkout_scripts(tmp_path, monkeypatch):
    folder = tmp_path / "benchmarks"
    folder.mkdir()
    for name in ("kernels", "model", "odometry"):
        (folder / f"bench_{name}.py").write_text(
            "import pathlib, sys\n"
            f"pathlib.Path(r'{tmp_path}', '{name}.args').write_text(' '.join(sys.argv[1:]))\n")
    monkeypatch.setattr(cli, "_bench_dir", lambda: folder)
    r = invoke("bench", "--which", "odometry", "--device", "cpu", "--quick", "--frames", 5)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "odometry.args").read_text() == "--device cpu --quick --frames 5"
    assert not (tmp_path / "kernels.args").exists()
    assert invoke("bench", "--device", "cpu").exit_code == 0
    assert (tmp_path / "kernels.args").read_text() == "--device cpu"
    assert (tmp_path / "model.args").is_file()
    (folder / "bench_model.py").write_text("import sys; sys.exit(3)\n")
    failed(invoke("bench", "--which", "model", "--device", "cpu"), "exited with code 3")
    r = invoke("bench", "--which", "gpu")
    assert r.exit_code == 2 and "which must be all or one of" in r.output
    monkeypatch.setattr(cli, "_bench_dir", lambda: None)
    failed(invoke("bench", "--device", "cpu"), "source checkout")


def test_bench_finds_this_checkout():
    folder = cli._bench_dir()
    assert folder is not None and (folder / "bench_odometry.py").is_file()


def test_bad_options_are_reported():
    r = invoke("simulate", "--out", "/tmp/x", "--scene", "moon")
    assert r.exit_code != 0 and "scene must be one of" in r.output
    r = invoke("baseline", "--method", "ndt", "--data", "/tmp", "--seq", "00", "--out", "/tmp/y")
    assert r.exit_code != 0 and "method must be one of" in r.output
    assert "kiss_icp" in r.output

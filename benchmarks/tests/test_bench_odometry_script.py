"""benchmarks/bench_odometry.py --breakdown runs end to end on the CPU: the timed parts of a
pipelined run (its runner's timeline) are written beside its row, and a
bad --switch-interval is refused, --sim-dir simulates once and reuses (a diagnosis tool:
its figures are not checked)."""

import json
import sys

import pytest

from script_runs import BENCHMARKS, load_script


def load():
    return load_script("bench_odometry", BENCHMARKS)


def test_breakdown_writes_the_runner_timeline_beside_the_row(tmp_path, capsys):
    mod = load()
    out = tmp_path / "o.json"
    mod.main(["--quick", "--no-kiss", "--breakdown", "--threads", "1", "--frames", "4",
              "--batch-size", "1", "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    piped = [r for r in rows if r["prefetch"] != 0]
    assert len(piped) == 1 and "breakdown" not in [r for r in rows if r["prefetch"] == 0][0]
    parts = piped[0]["breakdown"]
    assert parts["frames"] == 4 and parts["wall_s"] > 0
    assert parts["per-frame steps (main)"] > 0 and parts["reading (reader)"] > 0
    assert parts["runner"] == "PrefetchRunner" and parts["network batch (main)"] == 0
    assert all(v <= parts["wall_s"] * 1.5 for k, v in parts.items()
               if k not in ("frames", "runner"))
    assert "where a pipelined run's time goes" in capsys.readouterr().out


def test_switch_interval_must_be_positive():
    old = sys.getswitchinterval()
    with pytest.raises(SystemExit, match="switch-interval"):
        load().main(["--quick", "--switch-interval", "0"])
    assert sys.getswitchinterval() == old


def test_sim_dir_simulates_once_and_is_reused(tmp_path, capsys):
    """--sim-dir: the first run simulates the drive there, a later one with the same --frames
    reads it back, one with other --frames simulates its own drive beside it (the rows say
    whether CUDA graphs ran: never on the CPU)."""
    mod = load()
    sim = tmp_path / "sim"
    sim.mkdir()
    outs = []
    for i, frames in enumerate([4, 4, 5]):
        out = tmp_path / f"o{i}.json"
        mod.main(["--quick", "--no-kiss", "--threads", "1", "--frames", str(frames),
                  "--sim-dir", str(sim), "--json", str(out)])
        outs.append(json.loads(out.read_text())["rows"])
    printed = capsys.readouterr().out
    assert "simulated 4 frames" in printed and "reused 4 frames" in printed
    assert "simulated 5 frames" in printed
    assert (sim / "frames_4" / "done").is_file() and (sim / "frames_5" / "done").is_file()
    assert all(r["cuda_graphs"] is False for rows in outs for r in rows)
    assert outs[0][0]["frames"] == outs[1][0]["frames"] == 4 and outs[2][0]["frames"] == 5


def test_refine_config_reaches_the_hybrid_mode_and_is_refused_by_name(tmp_path, monkeypatch):
    """--refine-config sets the hybrid mode's RefineConfig (map_every here); without
    --refine, or with a key that is not a field, it is refused in one line."""
    mod = load()
    seen = []
    real = mod.make_odometry
    monkeypatch.setattr(mod, "make_odometry", lambda *a, **kw: seen.append(a) or real(*a, **kw))
    out = tmp_path / "o.json"
    mod.main(["--quick", "--no-kiss", "--threads", "1", "--frames", "4", "--refine", "p2pl",
              "--refine-config", "map_every=2,max_frames=5", "--json", str(out)])
    cfg = seen[0][-1]
    assert (cfg.map_every, cfg.max_frames) == (2, 5)
    assert "map_every=2" in json.loads(out.read_text())["rows"][0]["method"]
    with pytest.raises(SystemExit, match="add --refine p2pl"):
        mod.main(["--quick", "--refine-config", "map_every=2"])
    for bad, what in (("every=2", "takes key=value of"), ("map_every=0", "map_every must be >= 1"),
                      ("map_every=x", "not a number")):
        with pytest.raises(SystemExit, match=what):
            mod.main(["--quick", "--refine", "p2pl", "--refine-config", bad])


def test_shared_encoder_rows_and_the_union_of_kernel_spans(tmp_path):
    """--shared-encoder on,off gives a row pair for each way (the off rows say so); a bad
    value is refused in one line; the device timeline's busy time is the union of spans."""
    mod = load()
    out = tmp_path / "o.json"
    mod.main(["--quick", "--no-kiss", "--threads", "1", "--frames", "4", "--shared-encoder",
              "on,off", "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["shared_encoder"] for r in rows] == [True, True, False, False]
    assert "pairs encoded apart" in rows[2]["method"] and "apart" not in rows[0]["method"]
    with pytest.raises(SystemExit, match="--shared-encoder takes on, off or on,off"):
        mod.main(["--quick", "--shared-encoder", "yes"])
    from _gpu_timeline import union_s    # on the path once the benchmark is loaded
    assert union_s([(0, 2e6), (1e6, 3e6), (5e6, 6e6), (5.5e6, 5.6e6)]) == pytest.approx(4.0)
    assert union_s([]) == 0.0

"""The trainer on a tiny UnPWCSVDLO: logs, checkpoints, exact resume, budgets, errors."""

import itertools
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from unpwc_svdlo.data import PreprocessConfig
from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.train import (PreprocessedSequence, TrainConfig, build_trainer,
                               load_checkpoint_weights, train_main)
from unpwc_svdlo.train.__main__ import main as module_main
from unpwc_svdlo.train.augment import Augmentation
from unpwc_svdlo.train.pairs import open_sequences
from unpwc_svdlo.train.validate import validate

from script_runs import load_script   # scripts/eval_sim.py's export

TINY = {"model": {"num_points": [256, 64, 32, 16], "width": 0.125, "conv_k": 8, "cost_k": 8,
                  "predictor_k": 8, "context_points": 8},
        "batch_size": 2, "log_interval": 1, "preprocess.ransac_sample": 1024}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=5, seed=3, scene="legacy-street")      # 4 pairs: 2 steps an epoch
    simulate(out, seq="07", frames=4, seed=4, scene="legacy-street")
    return out


def run(root, out, val=("07",), **kw):
    kw.setdefault("overrides", TINY)
    return train_main(None, root, ["00"], list(val), out, device="cpu", **kw)


def params(path):
    return torch.load(path, weights_only=True)["model"]


def same_state(a, b):
    assert a.keys() == b.keys()
    return all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def straight(root, tmp_path_factory):
    """Two epochs in one go, the reference for the resume tests."""
    return run(root, tmp_path_factory.mktemp("straight") / "run", epochs=2)


def test_a_run_writes_config_logs_and_checkpoints(straight):
    cfg = TrainConfig.load(straight / "config.json")
    assert cfg.epochs == 2 and cfg.model.width == 0.125 and cfg.preprocess.num_points == 256
    records = [json.loads(line) for line in (straight / "log.jsonl").read_text().splitlines()]
    train = [r for r in records if r["event"] == "train"]
    assert [r["step"] for r in train] == list(range(1, 5))
    assert set(train[0]["levels"]) == {"0", "1", "2", "3"}
    assert all(np.isfinite(r["loss"]) and r["pairs_per_s"] > 0 for r in train)
    assert train[0]["lr"] == 1e-3
    val = [r for r in records if r["event"] == "val"]
    assert len(val) == 2 and set(val[0]["per_sequence"]) == {"07"}
    assert np.isfinite(val[0]["t_rel"]) and val[0]["best"]
    assert records[-1]["event"] == "stop" and records[-1]["reason"] == "done"
    for name in ("last.pt", "best.pt"):
        ck = torch.load(straight / name, weights_only=True)
        assert ck["config"]["model"]["width"] == 0.125
    last = torch.load(straight / "last.pt", weights_only=True)
    assert (last["epoch"], last["epoch_step"], last["step"]) == (2, 0, 4)
    assert set(last) >= {"optimizer", "scheduler", "rng"}
    assert not list(straight.glob(".*.tmp"))     # atomic writes leave no temporaries


def test_checkpoint_weights_rebuild_the_network(straight):
    mcfg, state = load_checkpoint_weights(straight / "best.pt")
    assert mcfg == ModelConfig(**TINY["model"])
    model = UnPWCSVDLO(mcfg)
    model.load_state_dict(state)
    with pytest.raises(FileNotFoundError):
        load_checkpoint_weights(straight / "nope.pt")
    (straight / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable"):
        load_checkpoint_weights(straight / "junk.pt")


def test_resume_after_an_epoch_is_bitwise_identical(root, straight, tmp_path):
    out = run(root, tmp_path / "run", epochs=1)
    assert torch.load(out / "last.pt", weights_only=True)["epoch"] == 1
    run(root, out, epochs=2, resume=True)
    a = torch.load(straight / "last.pt", weights_only=True)
    b = torch.load(out / "last.pt", weights_only=True)
    assert same_state(a["model"], b["model"])
    assert a["step"] == b["step"] and a["best_t_rel"] == b["best_t_rel"]
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)


def test_time_budget_stops_mid_epoch_and_resumes_exactly(root, straight, tmp_path):
    ticks = itertools.count()                  # a fake clock: one second per look
    trainer = build_trainer(None, root, ["00"], ["07"], tmp_path / "run", device="cpu",
                            epochs=2, time_budget=1.5, overrides=TINY,
                            clock=lambda: float(next(ticks)))
    assert trainer.fit() == "time_budget"
    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert (ck["epoch"], ck["epoch_step"], ck["step"]) == (0, 1, 1)
    out = run(root, tmp_path / "run", resume=True)
    assert same_state(params(out / "last.pt"), params(straight / "last.pt"))


def test_frame_gaps_reach_the_trainer_and_the_saved_config(root, tmp_path):
    trainer = build_trainer(None, root, ["00"], [], tmp_path / "run", device="cpu",
                            epochs=1, overrides={**TINY, "frame_gaps": [1, 2]})
    assert len(trainer.pairs) == 4 + 3                 # 5 frames: (k, k+1) and (k, k+2)
    assert {g for _, _, g in trainer.pairs.index} == {1, 2}
    assert TrainConfig.load(tmp_path / "run" / "config.json").frame_gaps == (1, 2)


def test_augmentation_reaches_the_pairs_and_follows_the_epoch(root, tmp_path):
    trainer = build_trainer(None, root, ["00"], [], tmp_path / "run", device="cpu",
                            epochs=2, overrides={**TINY, "reverse_prob": 0.5,
                                                 "yaw_max_deg": 20.0, "seed": 4,
                                                 "scale_max": 1.2, "turn_max_deg": 3.0,
                                                 "tilt_max_deg": 0.5})
    pairs = trainer.pairs
    assert pairs.augmentation == Augmentation(0.5, 20.0, 1.2, 3.0, 0.5) and pairs.seed == 4
    assert trainer.cfg.augmentation == pairs.augmentation
    assert trainer.fit() == "done" and pairs.epoch == 1      # set for each epoch's batches
    saved = TrainConfig.load(tmp_path / "run" / "config.json")
    assert (saved.reverse_prob, saved.yaw_max_deg, saved.scale_max, saved.turn_max_deg,
            saved.tilt_max_deg) == (0.5, 20.0, 1.2, 3.0, 0.5)


def test_max_steps_per_epoch_and_the_module_entry_point(root, tmp_path, capsys):
    argv = ["--data", str(root), "--train-seqs", "00", "--val-seqs", "", "--out",
            str(tmp_path / "run"), "--device", "cpu", "--epochs", "1",
            "--set", "max_steps_per_epoch=1"]
    argv += sum((["--set", f"{k}={json.dumps(v)}"] for k, v in TINY.items()), [])
    assert module_main(argv) == 0
    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert ck["step"] == 1 and not (tmp_path / "run" / "best.pt").exists()  # no validation
    out = capsys.readouterr().out
    assert f"run folder {tmp_path / 'run'}" in out               # the typer command's line
    assert module_main(argv) == 1                               # the folder holds a run
    assert "error: train: " in capsys.readouterr().err
    assert module_main([*argv, "--bogus"]) == 2                 # a bad option: usage error
    assert "No such option" in capsys.readouterr().err


def test_the_module_entry_point_is_the_typer_command(root, tmp_path, monkeypatch, capsys):
    """``python -m unpwc_svdlo.train`` shows and takes the options of ``unpwc-svdlo train``
    (the ones scripts/ and torchrun pass too), and under torchrun only rank 0 prints."""
    import subprocess
    import sys
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "unpwc_svdlo.train", "--help"], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for option in ("--config", "--data", "--train-seqs", "--val-seqs", "--out", "--resume",
                   "--device", "--epochs", "--time-budget", "--set", "--init",
                   "--preprocess-cac"):
        assert option in proc.stdout, option
    assert "python -m unpwc_svdlo.train" in proc.stdout
    import unpwc_svdlo.train as train_package
    calls = []
    monkeypatch.setattr(train_package, "train_main",
                        lambda *a, **kw: calls.append((a, kw)) or tmp_path / "run")
    argv = ["--data", str(root), "--train-seqs", "00", "--out", str(tmp_path / "run"),
            "--device", "cpu", "--epochs", "3", "--time-budget", "60", "--resume",
            "--set", "batch_size=4", "--set", 'model.head="mlp"', "--preprocess-cache",
            str(tmp_path / "c")]
    for rank, printed in (("1", False), ("0", True)):
        monkeypatch.setenv("RANK", rank)
        assert module_main(argv) == 0
        assert ("run folder" in capsys.readouterr().out) == printed
    (a, kw), _ = calls
    assert a[1:] == (root, "00", "", tmp_path / "run") and kw["resume"]
    assert (kw["epochs"], kw["time_budget"], kw["device"]) == (3, 60.0, "cpu")
    assert kw["overrides"] == {"batch_size": 4, "model.head": "mlp"}
    assert kw["preprocess_cache"] == tmp_path / "c" and kw["init"] is None


def test_bad_runs_get_clear_errors(root, straight, tmp_path):
    with pytest.raises(ValueError, match="different model config.*width"):
        run(root, straight, resume=True, overrides={**TINY, "model.width": 0.25})
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        run(root, tmp_path / "empty", resume=True)
    with pytest.raises(FileExistsError, match="already holds"):
        run(root, straight)
    with pytest.raises(FileNotFoundError, match="training sequence '99'"):
        train_main(None, root, ["99"], [], tmp_path / "x", device="cpu", overrides=TINY)
    with pytest.raises(ValueError, match="fewer than one batch"):
        train_main(None, root, ["07"], [], tmp_path / "y", device="cpu",
                   overrides={**TINY, "batch_size": 4})
    with pytest.raises(ValueError, match="unknown keys"):
        train_main(None, root, ["07"], [], tmp_path / "z", overrides={"bacth_size": 2})


class MotionReplay(torch.nn.Module):
    """Test double: returns the given point motions in call order (checks validation's
    chaining and direction conventions without a network)."""

    def __init__(self, motions):
        super().__init__()
        self.motions, self.k = motions, 0

    def forward(self, sp, sn, tp, tn):
        m = self.motions[self.k:self.k + sp.shape[0]]
        self.k += sp.shape[0]
        R, T = m[:, :3, :3].float(), m[:, :3, 3].float()
        return SimpleNamespace(R=R, T=T, rotations=[R], translations=[T], levels=[0])


def test_validation_scores_the_true_motions_as_perfect(root):
    (name, seq), = open_sequences(root, ["07"], "validation", need_poses=True)
    s = PreprocessedSequence(name, seq, PreprocessConfig(num_points=256), with_loss=False)
    poses = torch.from_numpy(seq.poses)
    # Point motion k -> k+1 is inv(pose_{k+1}) pose_k.
    true = torch.linalg.inv(poses[1:]) @ poses[:-1]
    res = validate(MotionReplay(true), [s], batch_size=2, device=torch.device("cpu"))
    assert res["t_rel"] < 1e-3 and res["r_rel"] < 1e-3
    wrong = validate(MotionReplay(torch.linalg.inv(true)), [s], 2, torch.device("cpu"))
    assert wrong["t_rel"] > 100


def test_init_warm_starts_a_new_run_from_weights(root, straight, tmp_path):
    """--init: the new run's network starts as the given weights (a checkpoint or exported
    float16 weights), with a fresh optimiser; the run folder records where it came from."""
    out = run(root, tmp_path / "warm", epochs=1, time_budget=0.0, init=straight / "best.pt")
    assert same_state(params(out / "last.pt"), params(straight / "best.pt"))
    ck = torch.load(out / "last.pt", weights_only=True)
    assert ck["step"] == 0 and not ck["optimizer"]["state"]
    record = json.loads((out / "init.json").read_text())
    assert record["init"] == str(straight / "best.pt")
    half = tmp_path / "half.pt"                  # what scripts/eval_sim.py --export writes
    torch.save({"config": {"model": TINY["model"]},
                "model": {k: v.half() for k, v in params(straight / "best.pt").items()}}, half)
    out = run(root, tmp_path / "warm16", epochs=1, init=half)
    assert torch.load(out / "last.pt", weights_only=True)["step"] == 2
    with pytest.raises(ValueError, match="does not go with resume"):
        run(root, out, resume=True, init=half)
    with pytest.raises(FileNotFoundError, match="init: no weights file"):
        run(root, tmp_path / "x", init=tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="different model"):
        run(root, tmp_path / "y", init=half,
            overrides={**TINY, "model": {**TINY["model"], "width": 0.25}})
    # Neighbourhood sizes may change (every parameter keeps its shape), with a warning.
    with pytest.warns(UserWarning, match="predictor_k 8 -> 3"):
        out = run(root, tmp_path / "k3", epochs=1, time_budget=0.0, init=half,
                  overrides={**TINY, "model": {**TINY["model"], "predictor_k": 3}})
    assert same_state(params(out / "last.pt"),
                      {k: v.float() for k, v in torch.load(half, weights_only=True)["model"]
                       .items()})


def test_ema_averages_the_weights_and_resumes_exactly(root, straight, tmp_path):
    """ema_decay: validation and best.pt see the moving average of the weights after each
    step (checked against the average computed by hand); training itself is unchanged, and
    resuming restores the average."""
    decay = 0.6
    ema = {**TINY, "ema_decay": decay}
    trainer = build_trainer(None, root, ["00"], ["07"], tmp_path / "run", device="cpu",
                            epochs=2, overrides=ema)
    snaps, step = [], trainer.train_step

    def recording(batch):
        out = step(batch)
        snaps.append({k: v.detach().clone() for k, v in trainer.raw_model.state_dict().items()})
        return out

    trainer.train_step = recording
    assert trainer.fit() == "done" and len(snaps) == 4
    averages, avg = [], None
    for s in snaps:           # the first step copies, every later one blends
        avg = s if avg is None else {k: decay * avg[k] + (1 - decay) * s[k] for k in s}
        averages.append(avg)
    out = tmp_path / "run"
    last = torch.load(out / "last.pt", weights_only=True)
    assert same_state(last["model"], params(straight / "last.pt"))   # training unchanged
    got = trainer.ema.module.state_dict()
    assert all(torch.allclose(got[k], averages[-1][k], atol=1e-6) for k in got)
    assert not same_state(got, last["model"])
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    val = [r for r in records if r["event"] == "val"]
    assert all(r["ema"] for r in val)
    best_epoch = max(r["epoch"] for r in val if r["best"])
    best = params(out / "best.pt")
    assert all(torch.allclose(best[k], averages[2 * best_epoch - 1][k], atol=1e-6) for k in best)
    # resume after epoch 1 gives the same average as the straight run
    half = run(root, tmp_path / "resumed", epochs=1, overrides=ema)
    run(root, half, epochs=2, resume=True, overrides=ema)
    again = torch.load(half / "last.pt", weights_only=True)
    assert same_state(again["ema"], last["ema"]) and same_state(again["model"], last["model"])
    plain = run(root, tmp_path / "plain", epochs=1)     # a run without the average
    with pytest.raises(ValueError, match="no weight average"):
        run(root, plain, epochs=2, resume=True, overrides=ema)


def test_inference_reads_the_average_of_a_last_checkpoint(root, tmp_path):
    """A run with ema_decay and no validation writes no best.pt; its last.pt offers the
    average, not the trained weights, to every inference reader, while
    resuming still continues the trained weights."""
    from unpwc_svdlo.loading import inference_state, load_weights
    out = run(root, tmp_path / "noval", epochs=1, overrides={**TINY, "ema_decay": 0.6},
              val=[])
    assert not (out / "best.pt").exists()
    last = torch.load(out / "last.pt", weights_only=True)
    average = {k[len("module."):]: v for k, v in last["ema"].items() if k != "n_averaged"}
    assert not same_state(average, last["model"])
    for state in (load_checkpoint_weights(out / "last.pt")[1], load_weights(out / "last.pt")[1],
                  inference_state(last)):
        assert same_state(state, average)
    UnPWCSVDLO(ModelConfig(**TINY["model"])).load_state_dict(average)
    load_script("eval_sim").export(out, tmp_path / "noval.pt")
    shipped = torch.load(tmp_path / "noval.pt", weights_only=True)["model"]
    assert all(shipped[k].dtype == torch.float16 for k in average if average[k].is_floating_point())
    assert same_state({k: v.float() for k, v in shipped.items()},
                      {k: v.half().float() for k, v in average.items()})
    plain = params(run(root, tmp_path / "plain", epochs=1) / "last.pt")
    assert same_state(load_checkpoint_weights(tmp_path / "plain" / "last.pt")[1], plain)
    broken = {**last, "ema": {"module.nope": torch.zeros(1), "n_averaged": torch.tensor(1)}}
    with pytest.raises(ValueError, match="weight average"):
        inference_state(broken)


def test_keep_epochs_writes_each_epochs_evaluated_network(root, tmp_path):
    """keep_epochs: every epoch's weight average lands in epoch_NNN.pt (the best one equal
    to best.pt, the last one to last.pt's average), resumed runs go on numbering, and
    eval_sim's export takes such a file; off, no epoch file is written."""
    keep = {**TINY, "ema_decay": 0.6, "keep_epochs": True}
    out = run(root, tmp_path / "run", epochs=1, overrides=keep)
    run(root, out, epochs=2, resume=True, overrides=keep)
    assert sorted(p.name for p in out.glob("epoch_*.pt")) == ["epoch_001.pt", "epoch_002.pt"]
    first, second = (torch.load(out / f"epoch_00{i}.pt", weights_only=True) for i in (1, 2))
    assert (first["kind"], first["epoch"], second["epoch"]) == ("epoch", 1, 2)
    assert not same_state(first["model"], second["model"])
    last = torch.load(out / "last.pt", weights_only=True)
    average = {k[len("module."):]: v for k, v in last["ema"].items() if k != "n_averaged"}
    assert same_state(second["model"], average)
    best = torch.load(out / "best.pt", weights_only=True)
    assert same_state(best["model"], (first, second)[best["epoch"] - 1]["model"])
    assert second["metrics"]["per_sequence"].keys() == {"07"}
    load_script("eval_sim").export(out / "epoch_001.pt", tmp_path / "e1.pt")
    shipped = torch.load(tmp_path / "e1.pt", weights_only=True)
    assert shipped["meta"]["epoch"] == 1
    assert shipped["config"] == first["config"]   # the recipe, for adapt on the export
    assert same_state({k: v.float() for k, v in shipped["model"].items()},
                      {k: v.half().float() for k, v in first["model"].items()})
    plain = run(root, tmp_path / "plain", epochs=1)
    assert not list(plain.glob("epoch_*.pt"))


def test_resuming_on_another_validation_set_restarts_best_and_keeps_the_old_best(root, tmp_path):
    """A best score is only comparable on the set that gave it: resumed on
    other validation sequences, the run logs the change, starts best tracking again and
    keeps the old best.pt under another name; resumed on the same set, nothing changes."""
    out = run(root, tmp_path / "run", epochs=1)
    assert torch.load(out / "last.pt", weights_only=True)["val_seqs"] == ["07"]
    run(root, out, epochs=2, resume=True)                       # the same set: no change
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert not [r for r in records if r["event"] == "val_set_changed"]
    assert not list(out.glob("best_before_*.pt"))
    best2 = (out / "best.pt").read_bytes()

    # A checkpoint written before the set was saved names it only through its metrics.
    last = torch.load(out / "last.pt", weights_only=True)
    del last["val_seqs"]
    torch.save(last, out / "last.pt")
    run(root, out, val=("07", "00"), epochs=3, resume=True)
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    changed = [r for r in records if r["event"] == "val_set_changed"]
    assert len(changed) == 1 and changed[0]["old"] == ["07"]
    assert changed[0]["new"] == ["00", "07"] and changed[0]["kept"] == "best_before_e2.pt"
    assert (out / "best_before_e2.pt").read_bytes() == best2      # kept, byte for byte
    val = [r for r in records if r["event"] == "val"]
    assert val[-1]["epoch"] == 3 and val[-1]["best"]            # the first score on the new set
    assert set(val[-1]["per_sequence"]) == {"00", "07"}
    ck = torch.load(out / "last.pt", weights_only=True)
    assert ck["val_seqs"] == ["00", "07"] and ck["best_t_rel"] == val[-1]["t_rel"]
    assert torch.load(out / "best.pt", weights_only=True)["epoch"] == 3


def test_dataloader_workers_change_nothing(root, straight, tmp_path):
    """num_workers > 0: the pairs are drawn and collated in worker processes, with the same
    batches and the same (seed, epoch, index) draws, so the same weights."""
    out = run(root, tmp_path / "run", epochs=2, overrides={**TINY, "num_workers": 2})
    assert same_state(params(out / "last.pt"), params(straight / "last.pt"))


@pytest.mark.parametrize("flag", [False, True])
def test_unchecked_kernels_scope_the_step_and_change_nothing_on_cpu(root, straight, tmp_path,
                                                                  monkeypatch, flag):
    """unchecked_kernels: the forward and the loss of every step run with the kernels' data
    checks off, and only they (validation and everything after are checked again); on the
    CPU, whose kernels check regardless, the run is bit-identical to a checked one."""
    import unpwc_svdlo._ext as ext
    import unpwc_svdlo.train.step as step_module
    import unpwc_svdlo.train.trainer as trainer_module
    trainer = build_trainer(None, root, ["00"], ["07"], tmp_path / "run", device="cpu",
                            epochs=2, overrides={**TINY, "unchecked_kernels": flag})
    seen = {"forward": [], "loss": [], "validation": []}
    forward, loss, validate_fn = (trainer.model.forward, step_module.unsupervised_loss,
                                  trainer_module.validate)

    def spy(name, fn, when=lambda: True):
        def wrapped(*args, **kwargs):
            if when():
                seen[name].append(ext._C._data_checks())
            return fn(*args, **kwargs)
        return wrapped

    # the training forwards (validation's run in eval mode)
    trainer.model.forward = spy("forward", forward, lambda: trainer.model.training)
    monkeypatch.setattr(step_module, "unsupervised_loss", spy("loss", loss))
    monkeypatch.setattr(trainer_module, "validate", spy("validation", validate_fn))
    assert trainer.fit() == "done"
    assert seen["forward"] == seen["loss"] == [not flag] * 4
    assert seen["validation"] == [True, True] and ext._C._data_checks()
    assert TrainConfig.load(tmp_path / "run" / "config.json").unchecked_kernels is flag
    assert same_state(params(tmp_path / "run" / "last.pt"), params(straight / "last.pt"))


def test_resuming_with_other_optimiser_settings_applies_them(root, tmp_path):
    """Loading the optimiser and scheduler states would silently restore the checkpoint's
    learning rate and StepLR schedule; a resume that asks for others gets them, as if the
    run had used them from the start, and says so in the log."""
    def lrs(out):
        ck = torch.load(out / "last.pt", weights_only=True)
        return ck, [g["lr"] for g in ck["optimizer"]["param_groups"]]

    out = run(root, tmp_path / "run", epochs=1)
    assert lrs(out)[1] == [pytest.approx(TrainConfig().lr)]
    new = {**TINY, "lr": 2e-3, "lr_step": 1, "weight_decay": 1e-4, "betas": [0.8, 0.95]}
    run(root, out, epochs=2, resume=True, overrides=new)
    ck, got = lrs(out)
    assert got == [pytest.approx(2e-3 * 0.5 ** 2)]    # two epochs done, halved after each
    group = ck["optimizer"]["param_groups"][0]
    assert group["weight_decay"] == 1e-4 and list(group["betas"]) == [0.8, 0.95]
    assert ck["scheduler"]["step_size"] == 1 and ck["config"]["lr"] == 2e-3
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    changed = [r for r in records if r["event"] == "schedule_changed"]
    assert len(changed) == 1 and changed[0]["lr_now"] == pytest.approx(1e-3)
    assert set(changed[0]["changed"]) == {"lr", "lr_step", "weight_decay", "betas"}
    straight = run(root, tmp_path / "straight", epochs=2, overrides=new)
    assert lrs(straight)[1] == got                 # the same rate as a run that began so
    run(root, out, epochs=3, resume=True)          # the checkpoint's own settings: no change
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len([r for r in records if r["event"] == "schedule_changed"]) == 1
    assert lrs(out)[1] == [pytest.approx(2e-3 * 0.5 ** 3)]


def test_a_preprocessing_cache_changes_nothing_and_serves_the_resumed_chunk(
        root, straight, tmp_path, monkeypatch):
    """--preprocess-cache: the first chunk writes the frames of 00 and 07, the resumed one
    reads them (nothing is preprocessed again) and ends on the weights of one straight run."""
    import unpwc_svdlo.train.pairs as pairs
    cache = tmp_path / "cache"
    out = run(root, tmp_path / "run", epochs=1, preprocess_cache=cache)
    assert sorted(p.name.split("-")[0] for p in cache.glob("*.pt")) == ["00", "07"]
    monkeypatch.setattr(pairs, "preprocess", lambda *a, **k: pytest.fail("preprocessed"))
    argv = ["--data", str(root), "--train-seqs", "00", "--val-seqs", "07", "--out", str(out),
            "--device", "cpu", "--epochs", "2", "--resume", "--preprocess-cache", str(cache)]
    assert module_main(argv) == 0
    assert same_state(params(out / "last.pt"), params(straight / "last.pt"))
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="preprocess_cache .*file.* is a file, not a folder"):
        run(root, tmp_path / "other", preprocess_cache=tmp_path / "file")

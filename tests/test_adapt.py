"""Odometry.adapt and Odometry.save: unsupervised fine-tuning on the user's frames, its guards
(held-back pairs pick the weights kept, the shipped weights are never written, short or bad
input refused in one line) and the checkpoint round trip."""

import dataclasses
import hashlib
import math
import types
import warnings

import numpy as np
import pytest
import torch

from unpwc_svdlo import Odometry
from unpwc_svdlo import adapt as adapt_module
from unpwc_svdlo.adapt import HOLD_EVERY, MIN_FRAMES
from unpwc_svdlo.data.preprocess import PreprocessConfig, prepare_for_loss, preprocess
from unpwc_svdlo.data.simulate import SimConfig, simulate_sequence
from unpwc_svdlo.loading import load_weights
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO
from unpwc_svdlo.odometry import WEIGHTS_DIR
from unpwc_svdlo.train.checkpoint import load_checkpoint
from unpwc_svdlo.train.config import TrainConfig
from unpwc_svdlo.train.loss import loss_normals, unsupervised_loss

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)
PRE = PreprocessConfig(num_points=256)


@pytest.fixture(scope="module")
def frames():
    scans, _, _ = simulate_sequence(SimConfig(frames=12, seed=0, scene="urban", sensor="hdl64",
                                              azimuth_steps=96))
    return scans


def make_odo(seed=0, **kw):
    torch.manual_seed(seed)
    state = UnPWCSVDLO(TINY).state_dict()
    return Odometry(weights=(TINY, state), preprocess=PRE, device="cpu", **kw)


def state_of(odo):
    return {k: v.clone() for k, v in odo.model.state_dict().items()}


def same_state(a, b):
    return set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def held_loss_by_hand(model, scans, pairs):
    """The mean loss over the pairs (k, k+1), from preprocessing and the loss alone (the
    paper's defaults for the loss clouds: the recipe of weights without one)."""
    cfg = TrainConfig(model=TINY, preprocess=PRE)
    total = 0.0
    for k in pairs:
        src = [torch.from_numpy(scans[j][:, :3]).contiguous() for j in (k, k + 1)]
        (sp, sn), (tp, tn) = preprocess(src[0], PRE), preprocess(src[1], PRE)
        q0, q1 = prepare_for_loss(src[0], cfg.preprocess), prepare_for_loss(src[1], cfg.preprocess)
        with torch.no_grad():
            out = model(sp[None], sn[None], tp[None], tn[None])
            loss = unsupervised_loss(out.rotations, out.translations, out.levels, q0[None],
                                     q1[None], loss_normals(q1, cfg.loss_normal_k)[None])
        total += float(loss.total)
    return total / len(pairs)


def test_adapt_trains_on_the_pairs_and_keeps_the_best_held_back_state(frames):
    odo = make_odo()
    before = state_of(odo)
    want_before = held_loss_by_hand(odo.model, frames, [HOLD_EVERY // 2])
    s = odo.adapt(frames, steps=3, progress=False)
    # 11 pairs: pair 5 held back, 10 trained on, one batch of 10 an epoch
    assert (s.train_pairs, s.held_pairs, s.batch_size, s.steps) == (10, 1, 10, 3)
    assert s.frames == 12 and s.stopped == "steps" and s.lr == 1e-3
    assert "paper's defaults" in s.recipe
    assert s.loss_before == pytest.approx(want_before, rel=1e-5)
    losses = [h["held_loss"] for h in s.history]
    assert [h["step"] for h in s.history] == [0, 1, 2, 3]
    assert s.loss_after == min(losses) and s.loss_last == losses[-1]
    assert s.kept_step == [0, 1, 2, 3][int(np.argmin(losses))]
    assert s.loss_after == pytest.approx(held_loss_by_hand(odo.model, frames, [5]), rel=1e-5)
    assert same_state(state_of(odo), before) == (s.kept == "initial")
    assert not odo.model.training and odo.adapted is s
    assert s.message.startswith("3 steps in")


def test_a_rising_held_back_loss_keeps_the_earlier_state(frames, monkeypatch):
    """The network starts spoiled (its weights times -3); the first step puts the weights
    back, the third spoils them again: the held-back loss falls, then rises, and the state
    of the best evaluation before the rise is put back bit for bit, as the summary says."""
    odo = make_odo()
    good = state_of(odo)
    with torch.no_grad():
        for p in odo.model.parameters():
            p.mul_(-3.0)
    snaps, real, count = {}, adapt_module.optimisation_step, [0]

    def steering(model, *a, **kw):
        out = real(model, *a, **kw)
        count[0] += 1
        if count[0] == 1:
            model.load_state_dict(good)
        elif count[0] == 3:
            with torch.no_grad():
                for p in model.parameters():
                    p.mul_(-3.0)
        snaps[count[0]] = state_of(odo)
        return out
    monkeypatch.setattr(adapt_module, "optimisation_step", steering)
    s = odo.adapt(frames, steps=4, progress=False)
    losses = {h["step"]: h["held_loss"] for h in s.history}
    assert losses[1] < losses[0] and losses[3] > min(losses[1], losses[2])
    assert s.kept == "earlier" and s.kept_step in (1, 2) and s.steps == 4
    assert s.loss_after == min(losses.values()) == losses[s.kept_step] < s.loss_last
    assert same_state(state_of(odo), snaps[s.kept_step])
    assert f"rose after step {s.kept_step}: that state kept" in s.message


def small_batches(monkeypatch, size=2):
    """adapt's recipe with batches of ``size`` pairs: 10 pairs trained on, 5 steps an epoch."""
    real = adapt_module.training_config

    def recipe(odo):
        cfg, source = real(odo)
        return dataclasses.replace(cfg, batch_size=size), source
    monkeypatch.setattr(adapt_module, "training_config", recipe)


def test_reading_the_losses_a_few_steps_at_a_time_changes_nothing(frames, monkeypatch):
    """The steps' losses read back every step or three at a time: the same summary (every
    evaluation, the training losses' means) and the same weights, bit for bit."""
    small_batches(monkeypatch)
    runs = []
    for every in (1, 3):
        monkeypatch.setattr(adapt_module, "LOSS_READ_EVERY", every)
        odo = make_odo()
        s = odo.adapt(frames, steps=7, progress=False)
        runs.append((s, state_of(odo)))
    (a, wa), (b, wb) = runs
    assert a.steps == b.steps == 7 and a.batch_size == 2
    strip = [{k: v for k, v in h.items() if k != "seconds"} for h in a.history]
    assert strip == [{k: v for k, v in h.items() if k != "seconds"} for h in b.history]
    assert [h["step"] for h in a.history] == [0, 5, 7]
    assert (a.loss_after, a.kept_step) == (b.loss_after, b.kept_step)
    assert same_state(wa, wb)


def test_a_non_finite_loss_stops_at_the_next_read_and_keeps_the_best_state(frames,
                                                                            monkeypatch):
    """The second step's loss is NaN; its losses are read three steps at a time, so the run
    stops after step 3, and the weights go back to the last state evaluated (the initial
    one: no epoch ended)."""
    small_batches(monkeypatch)
    monkeypatch.setattr(adapt_module, "LOSS_READ_EVERY", 3)
    odo = make_odo()
    before = state_of(odo)
    real, count = adapt_module.optimisation_step, [0]

    def poisoned(*a, **kw):
        out = real(*a, **kw)
        count[0] += 1
        return dataclasses.replace(out, total=out.total * math.nan) if count[0] == 2 else out
    monkeypatch.setattr(adapt_module, "optimisation_step", poisoned)
    s = odo.adapt(frames, steps=8, progress=False)
    assert s.stopped == "non-finite loss" and s.steps == 3 and count[0] == 3
    assert s.kept == "initial" and math.isnan(s.loss_last)
    assert same_state(state_of(odo), before)


def test_a_loss_that_never_falls_leaves_the_weights_as_they_were(frames):
    odo = make_odo()
    before = state_of(odo)
    s = odo.adapt(frames, steps=2, lr=5.0, progress=False)       # far too large a step
    assert s.kept == "initial" and s.kept_step == 0 and s.loss_after == s.loss_before
    assert same_state(state_of(odo), before)
    assert "the weights are as they were" in s.message


def test_time_budget_zero_takes_no_step(frames):
    odo = make_odo()
    before = state_of(odo)
    s = odo.adapt(frames, time_budget=0, progress=False)
    assert s.steps == 0 and s.stopped == "time_budget" and s.kept == "initial"
    assert same_state(state_of(odo), before) and "no step taken" in s.message


def test_an_interrupted_adapt_puts_the_weights_back(frames, monkeypatch):
    odo = make_odo()
    before = state_of(odo)
    real, count = adapt_module.optimisation_step, [0]

    def interrupted(*a, **kw):
        count[0] += 1
        if count[0] == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)
    monkeypatch.setattr(adapt_module, "optimisation_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        odo.adapt(frames, steps=3, progress=False)
    assert same_state(state_of(odo), before) and not odo.model.training


def test_save_round_trip(frames, tmp_path):
    odo = make_odo()
    s = odo.adapt(frames, steps=1, progress=False)
    path = odo.save(tmp_path / "sub" / "adapted.pt")
    assert path == tmp_path / "sub" / "adapted.pt" and path.is_file()
    assert not list(path.parent.glob(".*.tmp"))                 # written atomically
    raw = torch.load(path, weights_only=True)
    assert raw["kind"] == "adapted" and raw["meta"]["adapt"]["steps"] == s.steps
    TrainConfig.from_dict(raw["config"])                        # the whole recipe
    cfg, state = load_weights(path)
    assert cfg == TINY and same_state(state, state_of(odo))
    assert load_checkpoint(path)["model"].keys() == state.keys()   # train's reader too
    again = Odometry(weights=path, preprocess=PRE, device="cpu")
    assert same_state(state_of(again), state_of(odo))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = odo.run(frames[:4], progress=False).poses
        b = again.run(frames[:4], progress=False).poses
    assert np.array_equal(a, b)
    # an adapted checkpoint adapts again with the recipe it carries
    s2 = again.adapt(frames, steps=1, progress=False)
    assert s2.recipe.endswith("(its training config)")


def test_save_refuses_the_shipped_weights_folder(tmp_path):
    odo = make_odo()
    shipped = {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
               for p in WEIGHTS_DIR.glob("*")}
    link = tmp_path / "link"
    link.symlink_to(WEIGHTS_DIR, target_is_directory=True)
    for bad in (WEIGHTS_DIR / "lite.pt", WEIGHTS_DIR / "new.pt", WEIGHTS_DIR / "a" / "b.pt",
                link / "lite.pt"):
        with pytest.raises(ValueError, match="shipped weights folder .* never written"):
            odo.save(bad)
    with pytest.raises(ValueError, match="is a folder"):
        odo.save(tmp_path)
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in WEIGHTS_DIR.glob("*")} == shipped


@pytest.mark.skipif(not (WEIGHTS_DIR / "lite.pt").is_file(), reason="lite.pt not shipped")
def test_adapting_shipped_weights_takes_their_recipe_and_never_writes_them(tmp_path):
    scans, _, _ = simulate_sequence(SimConfig(frames=MIN_FRAMES, seed=1, scene="urban",
                                              sensor="hdl64", azimuth_steps=128))
    files = sorted(WEIGHTS_DIR.glob("*"))
    before = [(p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest()) for p in files]
    odo = Odometry.from_pretrained(device="cpu", name="lite")
    s = odo.adapt(scans, steps=1, progress=False)
    recipe = TrainConfig.load(WEIGHTS_DIR / "lite_config.json")
    # the recipe the file carries (an exported epoch holds its run's whole training
    # configuration), else the one beside it: either way the run's, the same settings
    assert s.recipe.endswith(("lite.pt (its training config)", "lite_config.json"))
    assert s.lr == recipe.lr
    saved = torch.load(WEIGHTS_DIR / "lite.pt", map_location="cpu", weights_only=True)["config"]
    if set(saved) - {"model"}:
        assert TrainConfig.from_dict(saved) == recipe
    assert recipe.ema_decay > 0                        # the recipe's average is not used
    train = sum(MIN_FRAMES - g for g in recipe.frame_gaps) - 1   # the recipe's gaps, one held
    assert (s.train_pairs, s.held_pairs, s.batch_size) == (train, 1, min(recipe.batch_size, train))
    odo.save(tmp_path / "lite_adapted.pt")
    assert Odometry(weights=tmp_path / "lite_adapted.pt", device="cpu").config == odo.config
    assert [(p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in files] == before


# -- bad input --------------------------------------------------------------------------------

@pytest.mark.parametrize("count, words", [
    (0, "no frames given"), (1, "1 frame given"), (5, "5 frames given")])
def test_too_few_frames_are_refused_in_one_line(frames, count, words):
    given = frames[:count]
    with pytest.raises(ValueError, match=f"Odometry.adapt: {words}; adaptation needs at least "
                                         f"{MIN_FRAMES} consecutive usable frames") as err:
        make_odo().adapt(given, progress=False)
    assert "\n" not in str(err.value)


def test_a_short_generator_is_refused_after_reading_it(frames):
    with pytest.raises(ValueError, match=r"3 frames given \(2 pairs of consecutive usable "
                                         r"frames\); adaptation needs at least 6"):
        make_odo().adapt((s for s in frames[:3]), progress=False)


def test_non_finite_scans(frames):
    bad = [f.copy() for f in frames]
    bad[2][:, :3] = np.nan                                     # nothing finite
    bad[7][::3, 0] = np.inf                                    # a third of it: still usable
    with pytest.raises(ValueError, match=r"^Odometry.adapt: frame 2: no finite points among "
                                         r"\d+ \(all NaN or inf\)$"):
        make_odo(bad_frames="raise").adapt(bad, steps=1, progress=False)
    with pytest.warns(UserWarning, match="frame 2 left out"):
        s = make_odo().adapt(bad, steps=1, progress=False)
    assert list(s.skipped_frames) == [2]
    assert s.train_pairs + s.held_pairs == 1 + 8               # frames 0-1 and 3-11
    nan = [np.full_like(f, np.nan) for f in frames]
    with pytest.warns(UserWarning), pytest.raises(ValueError, match=r"12 frames given, 12 of "
                                                  r"them unusable \(0 pairs"):
        make_odo().adapt(nan, progress=False)


@pytest.mark.parametrize("kw, words", [
    (dict(steps=0), "steps must be a positive int"), (dict(steps=1.5), "steps must be"),
    (dict(time_budget=-1), "time_budget must be a number >= 0"),
    (dict(time_budget=float("nan")), "time_budget must be"),
    (dict(lr=0), "lr must be a positive number"), (dict(lr=True), "lr must be"),
    (dict(check="icp"), "check must be None or 'hybrid'")])
def test_bad_options(frames, kw, words):
    with pytest.raises(ValueError, match=f"Odometry.adapt: {words}"):
        make_odo().adapt(frames, progress=False, **kw)


def test_wrong_scan_types_raise(frames):
    with pytest.raises(TypeError, match="numpy array or a torch tensor"):
        make_odo().adapt([frames[0]] * 3 + ["scan"] * 3, progress=False)


def test_a_network_without_per_level_poses_is_refused(frames):
    class StandIn(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))

        def forward(self, sp, sn, tp, tn):
            eye = torch.eye(3).expand(sp.shape[0], 3, 3)
            return types.SimpleNamespace(R=eye, T=torch.zeros(sp.shape[0], 3), eigvals=None)
    odo = Odometry(TINY, model=StandIn(), preprocess=PRE, device="cpu")
    with pytest.raises(ValueError, match="no per-level poses"):
        odo.adapt(frames, steps=1, progress=False)


def t_rel_between(state, frames, ref_refine):
    """t_rel of the network alone with ``state`` against the hybrid mode's trajectory with
    ``state``, each from its own Odometry (the check's reference, by hand)."""
    from unpwc_svdlo.eval import kitti_metrics
    runs = {}
    for refine in (None, ref_refine):
        odo = Odometry(weights=(TINY, state), preprocess=PRE, device="cpu", refine=refine)
        runs[refine] = np.asarray(odo.run(frames, progress=False).poses, dtype=np.float64)
    return runs, float(kitti_metrics(runs[ref_refine], runs[None])["t_rel"])


def test_hybrid_check_scores_the_network_alone_against_the_hybrid_trajectory(frames):
    """``check="hybrid"``: the summary's ``before`` is the network alone's t_rel against the
    hybrid mode's trajectory, both with the weights as they were, and ``after`` the same
    for the weights kept (against the same reference); the weights stay only if closer.
    (Seed 1: three steps lower this tiny network's held-back loss.)"""
    odo = make_odo(1)
    initial = state_of(odo)
    s = odo.adapt(frames, steps=3, progress=False, check="hybrid")
    runs, before = t_rel_between(initial, frames, "p2pl")
    c = s.check
    assert c["reference"].startswith("the hybrid mode") and c["metric"] == "t_rel"
    assert c["before"] == pytest.approx(before, abs=1e-4)
    from unpwc_svdlo.eval import kitti_metrics
    alone = Odometry(weights=(TINY, state_of(odo)), preprocess=PRE, device="cpu", refine=None)
    now = float(kitti_metrics(runs["p2pl"], np.asarray(alone.run(frames, progress=False).poses,
                                                       dtype=np.float64))["t_rel"])
    if c["passed"]:
        assert c["after"] == pytest.approx(now, abs=1e-4) and c["after"] < c["before"]
        assert s.kept == "last"
        assert "check: the network alone" in s.message
    else:
        assert s.kept == "initial" and same_state(state_of(odo), initial)
        assert "not closer: the weights are as they were" in s.message
    assert s.to_dict()["check"] == c


@pytest.mark.parametrize("closer", [True, False])
def test_hybrid_check_puts_back_weights_that_are_not_closer(frames, monkeypatch, closer):
    """Steered distances: a trained state that is not closer to the reference is replaced
    by the weights as they were, bit for bit, whatever the held-back loss said; one that is
    closer stays as the held-back loss picked it."""
    odo = make_odo(1)
    initial = state_of(odo)
    plain = make_odo(1).adapt(frames, steps=3, progress=False)
    assert plain.kept == "last"                      # training moved the weights
    calls = []

    def steered(ref, poses):
        calls.append(len(poses))
        return 2.0 if len(calls) == 1 else (1.0 if closer else 3.0)
    monkeypatch.setattr(adapt_module, "_distance", steered)
    s = odo.adapt(frames, steps=3, progress=False, check="hybrid")
    assert len(calls) == 2 and calls[0] == len(frames)
    assert s.check["passed"] is closer and s.check["before"] == 2.0
    assert s.check["after"] == (1.0 if closer else 3.0)
    if closer:
        assert s.kept == plain.kept and s.loss_after == plain.loss_after
        assert not same_state(state_of(odo), initial)
    else:
        assert s.kept == "initial" and s.kept_step == 0 and s.loss_after == s.loss_before
        assert same_state(state_of(odo), initial)
        assert "2.00 -> 3.00 % t_rel" in s.message and "not closer" in s.message


def test_hybrid_check_needs_frames_it_can_read_again(frames):
    with pytest.raises(ValueError, match="check='hybrid' runs over the frames again"):
        make_odo().adapt(iter(frames), progress=False, check="hybrid")

"""Frame pairs: preprocessing once, pair indexing, padded collation, sequence errors."""

import os

import numpy as np
import pytest
import torch

from unpwc_svdlo.data import PreprocessConfig, open_sequence, prepare_for_loss, preprocess
from unpwc_svdlo.data.scans import write_scan
from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.train import FramePairs, PreprocessedSequence, collate_pairs, loss_normals
from unpwc_svdlo.train.augment import Augmentation
from unpwc_svdlo.train.pairs import open_sequences

PRE = PreprocessConfig(num_points=256)


def pairs(sequences, seed=0, gaps=(1,), **augmentation):
    """:class:`FramePairs` with the :class:`Augmentation` of these fields."""
    return FramePairs(sequences, gaps, Augmentation(**augmentation), seed)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=5, seed=1, scene="legacy-street")
    simulate(out, seq="01", frames=4, seed=2, scene="legacy-street")
    return out


@pytest.fixture(scope="module")
def prepped(root):
    return [PreprocessedSequence(name, seq, PRE, 16)
            for name, seq in open_sequences(root, ["00", "01"])]


def test_each_frame_is_preprocessed_once_as_the_data_functions_do(root, prepped):
    s = prepped[0]
    seq = open_sequence(root, "00")
    assert s.points.shape == (5, 256, 3) and s.normals.shape == (5, 256, 3)
    assert len(s.loss_points) == 5 and s.poses.shape == (5, 4, 4)
    for i in (0, 4):
        p, n = preprocess(seq[i], PRE)
        q = prepare_for_loss(seq[i], PRE)
        assert torch.equal(s.points[i], p) and torch.equal(s.normals[i], n)
        assert torch.equal(s.loss_points[i], q)
        assert torch.equal(s.loss_normals[i], loss_normals(q, 16))
    assert s.points.device.type == "cpu"


def test_pairs_span_every_sequence_in_order(prepped):
    ds = FramePairs(prepped)
    assert len(ds) == 4 + 3
    item = ds[5]          # sequence 1, pair (1, 2)
    assert (item["seq"], item["frame"]) == (1, 1)
    assert torch.equal(item["src_points"], prepped[1].points[1])
    assert torch.equal(item["tgt_points"], prepped[1].points[2])
    assert torch.equal(item["tgt_loss"], prepped[1].loss_points[2])
    assert torch.equal(item["tgt_loss_normals"], prepped[1].loss_normals[2])


def test_frame_gaps_add_pairs_further_apart(prepped):
    one = FramePairs(prepped)
    ds = FramePairs(prepped, gaps=(1, 2))
    # sequence 0 (5 frames): 4 pairs a gap apart, 3 two apart; sequence 1 (4 frames): 3 + 2
    assert len(ds) == 4 + 3 + 3 + 2
    assert [ds.index[i] for i in range(len(ds))][:8] == \
        [(0, 0, 1), (0, 1, 1), (0, 2, 1), (0, 3, 1), (0, 0, 2), (0, 1, 2), (0, 2, 2), (1, 0, 1)]
    item = ds[5]          # sequence 0, pair (1, 3)
    assert (item["seq"], item["frame"], item["gap"]) == (0, 1, 2)
    assert torch.equal(item["src_points"], prepped[0].points[1])
    assert torch.equal(item["tgt_points"], prepped[0].points[3])
    assert torch.equal(item["tgt_normals"], prepped[0].normals[3])
    assert torch.equal(item["tgt_loss"], prepped[0].loss_points[3])
    assert torch.equal(item["tgt_loss_normals"], prepped[0].loss_normals[3])
    # gap 1 alone is the paper's pairs, unchanged
    assert one.index == [(j, k, g) for j, k, g in ds.index if g == 1]
    assert collate_pairs([ds[0], ds[5]])["gap"].tolist() == [1, 2]
    for bad in ((), (0,), (1, 1), (2.0,)):
        with pytest.raises(ValueError, match="gaps must be distinct integers"):
            FramePairs(prepped, gaps=bad)
    with pytest.raises(ValueError, match="no pairs"):
        FramePairs(prepped, gaps=(5,))


def _rz(yaw: float) -> torch.Tensor:
    c, s = np.cos(yaw), np.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)


def _ry(pitch: float) -> torch.Tensor:
    c, s = np.cos(pitch), np.sin(pitch)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float32)


def _check_split(ds, plain, key, rot, max_deg, others):
    """Every item of ``ds`` is ``plain``'s with the source's clouds (network and loss, points
    and normals) turned by +d/2 and the target's by -d/2 (``rot(angle)`` the turn), d =
    item[key] in [-max_deg, max_deg] degrees, spread and distinct; ``others`` the draws that
    stay off; collated as (B,) float64, 0.0 without the option."""
    draws = []
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        d = item[key]
        assert 0.0 < abs(d) <= np.radians(max_deg)
        assert {k: item[k] for k in others} == others
        draws.append(d)
        for keys, half in ((("src_points", "src_normals", "src_loss"), d / 2),
                           (("tgt_points", "tgt_normals", "tgt_loss", "tgt_loss_normals"),
                            -d / 2)):
            for k in keys:
                torch.testing.assert_close(item[k], ref[k] @ rot(half).T, atol=1e-5, rtol=0)
    assert len(draws) > 2 and min(draws) < 0.0 < max(draws) and len(set(draws)) == len(draws)
    torch.testing.assert_close(collate_pairs([ds[0], ds[1]])[key],
                               torch.tensor(draws[:2], dtype=torch.float64))
    assert plain[0][key] == 0.0 and collate_pairs([plain[0]])[key].item() == 0.0


def _split_motion(root, key, rot):
    """The first pair of street 00 with ``key``_max_deg 10: checks through the points that
    the pose mapping its source onto its target is (H R H, H t), H = rot(-d/2), (R, t) the
    true motion; returns the item, the true motion and H R H."""
    (name, seq), = open_sequences(root, ["00"])
    s = PreprocessedSequence(name, seq, PRE, 16)
    item = pairs([s], seed=2, **{f"{key}_max_deg": 10.0})[0]
    h = rot(-item[key] / 2).double()
    motion = torch.from_numpy(np.linalg.inv(s.poses[1]) @ s.poses[0])   # frame 0 -> frame 1
    r, t = h @ motion[:3, :3] @ h, h @ motion[:3, 3]
    src = s.points[0].double()
    want = (src @ motion[:3, :3].T + motion[:3, 3]) @ h.T   # truly moved, then the target's turn
    got = item["src_points"].double() @ r.T + t
    torch.testing.assert_close(got, want, atol=1e-4, rtol=0)
    return item, motion, r


def test_reversed_pairs_swap_source_and_target(prepped):
    ds = pairs(prepped, reverse_prob=1.0)
    item = ds[5]          # sequence 1, pair (1, 2), given as (2, 1)
    assert (item["seq"], item["frame"], item["gap"], item["yaw"]) == (1, 2, -1, 0.0)
    s = prepped[1]
    assert torch.equal(item["src_points"], s.points[2]) and \
        torch.equal(item["src_normals"], s.normals[2])
    assert torch.equal(item["tgt_points"], s.points[1]) and \
        torch.equal(item["tgt_normals"], s.normals[1])
    assert torch.equal(item["src_loss"], s.loss_points[2])
    assert torch.equal(item["tgt_loss"], s.loss_points[1])
    assert torch.equal(item["tgt_loss_normals"], s.loss_normals[1])
    assert collate_pairs([item, ds[0]])["gap"].tolist() == [-1, -1]
    # off by default and at probability 0: the paper's pairs, item for item
    plain, zero = FramePairs(prepped), pairs(prepped, reverse_prob=0.0, yaw_max_deg=0.0)
    for i in range(len(plain)):
        a, b = plain[i], zero[i]
        assert all(torch.equal(a[k], b[k]) for k in ("src_points", "tgt_loss_normals"))
        assert a["gap"] == 1 and a["yaw"] == 0.0


def test_yaw_turns_both_clouds_of_a_pair_by_one_angle(prepped):
    ds = pairs(prepped, yaw_max_deg=30.0, seed=3)
    plain = FramePairs(prepped)
    yaws = []
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        yaw = item["yaw"]
        assert abs(yaw) <= np.radians(30.0) and yaw != 0.0
        yaws.append(yaw)
        rz = _rz(yaw)
        for key in ("src_points", "src_normals", "tgt_points", "tgt_normals", "src_loss",
                    "tgt_loss", "tgt_loss_normals"):
            torch.testing.assert_close(item[key], ref[key] @ rz.T, atol=1e-5, rtol=0)
            torch.testing.assert_close(item[key][:, 2], ref[key][:, 2])   # about z only
    assert len(set(yaws)) == len(yaws)
    torch.testing.assert_close(collate_pairs([ds[0], ds[1]])["yaw"],
                               torch.tensor(yaws[:2], dtype=torch.float64))


def test_turned_pairs_keep_the_true_motion_in_the_turned_frame(root):
    """The pose that maps the turned source onto the turned target is Q T Q^-1, T the
    simulator's true motion: checked through the points, every source point moved by it
    lands where the same turn puts the truly moved point."""
    (name, seq), = open_sequences(root, ["00"])
    s = PreprocessedSequence(name, seq, PRE, 16)
    ds = pairs([s], yaw_max_deg=90.0, seed=1)
    item = ds[0]
    q = _rz(item["yaw"]).double()
    motion = torch.from_numpy(np.linalg.inv(s.poses[1]) @ s.poses[0])   # frame 0 -> frame 1
    turned = torch.eye(4, dtype=torch.float64)
    turned[:3, :3] = q @ motion[:3, :3] @ q.T
    turned[:3, 3] = q @ motion[:3, 3]
    src = s.points[0].double()
    want = (src @ motion[:3, :3].T + motion[:3, 3]) @ q.T
    got = item["src_points"].double() @ turned[:3, :3].T + turned[:3, 3]
    torch.testing.assert_close(got, want, atol=1e-4, rtol=0)


def test_scale_multiplies_the_points_of_a_pair_by_one_factor(prepped):
    """scale_max: every point cloud of a pair (network and loss) times one factor in
    [1/scale_max, scale_max], the normals untouched; the factors spread over the range."""
    ds = pairs(prepped, scale_max=1.5, seed=2)
    plain = FramePairs(prepped)
    scales = []
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        f = item["scale"]
        assert 1 / 1.5 <= f <= 1.5
        assert f != 1.0
        assert item["yaw"] == 0.0
        assert item["gap"] == 1
        scales.append(f)
        for key in ("src_points", "tgt_points", "src_loss", "tgt_loss"):
            torch.testing.assert_close(item[key], ref[key] * f, atol=1e-5, rtol=1e-6)
        for key in ("src_normals", "tgt_normals", "tgt_loss_normals"):
            assert torch.equal(item[key], ref[key])
    assert min(scales) < 1.0 < max(scales)
    torch.testing.assert_close(collate_pairs([ds[0], ds[1]])["scale"],
                               torch.tensor(scales[:2], dtype=torch.float64))
    assert plain[0]["scale"] == 1.0 and collate_pairs([plain[0]])["scale"].item() == 1.0


def test_scaled_pairs_keep_the_rotation_and_scale_the_translation(root):
    """The pose that maps the scaled source onto the scaled target is (R, f t), (R, t) the
    simulator's true motion: checked through the points."""
    (name, seq), = open_sequences(root, ["00"])
    s = PreprocessedSequence(name, seq, PRE, 16)
    item = pairs([s], scale_max=2.0, seed=5)[0]
    f = item["scale"]
    motion = torch.from_numpy(np.linalg.inv(s.poses[1]) @ s.poses[0])   # frame 0 -> frame 1
    src = s.points[0].double()
    want = (src @ motion[:3, :3].T + motion[:3, 3]) * f
    got = item["src_points"].double() @ motion[:3, :3].T + f * motion[:3, 3]
    torch.testing.assert_close(got, want, atol=1e-4, rtol=0)


def test_adding_the_scale_draw_left_the_older_draws_as_they_were(prepped):
    """Runs made before scale_max existed resume onto the same reversals and turns."""
    old = pairs(prepped, reverse_prob=0.5, yaw_max_deg=10.0, seed=7)
    new = pairs(prepped, reverse_prob=0.5, yaw_max_deg=10.0, seed=7, scale_max=1.3)
    for i in range(len(old)):
        assert (old[i]["gap"], old[i]["yaw"]) == (new[i]["gap"], new[i]["yaw"])
        assert old[i]["scale"] == 1.0 != new[i]["scale"]


def test_turn_splits_one_yaw_between_the_two_clouds_of_a_pair(prepped):
    """turn_max_deg: the source's clouds (network and loss, points and normals) turned by
    +d/2 about z, the target's by -d/2, d in [-turn_max_deg, turn_max_deg]."""
    _check_split(pairs(prepped, turn_max_deg=4.0, seed=6), FramePairs(prepped), "turn",
                 _rz, 4.0, {"yaw": 0.0, "scale": 1.0, "tilt": 0.0})


def test_turned_pairs_drive_the_same_arc_with_another_yaw(root):
    """The pose that maps the turned source onto the turned target is
    (Rz(-d/2) R Rz(-d/2), Rz(-d/2) t): its yaw is the true one minus d, and the chord's
    direction moves by half of that, as on a circular arc (checked through the points)."""
    item, motion, rot = _split_motion(root, "turn", _rz)
    yaw = lambda r: float(torch.atan2(r[1, 0], r[0, 0]))                 # noqa: E731
    assert yaw(rot) == pytest.approx(yaw(motion[:3, :3]) - item["turn"], abs=1e-6)


def test_adding_the_turn_draw_left_the_older_draws_as_they_were(prepped):
    old = pairs(prepped, reverse_prob=0.5, yaw_max_deg=10.0, seed=7, scale_max=1.3)
    new = pairs(prepped, reverse_prob=0.5, yaw_max_deg=10.0, seed=7, scale_max=1.3,
                     turn_max_deg=2.0)
    for i in range(len(old)):
        assert (old[i]["gap"], old[i]["yaw"], old[i]["scale"]) == (
            new[i]["gap"], new[i]["yaw"], new[i]["scale"])
        assert old[i]["turn"] == 0.0 != new[i]["turn"]


def test_tilt_splits_one_pitch_between_the_two_clouds_of_a_pair(prepped):
    """tilt_max_deg: the source's clouds turned by +d/2 about y, the target's by -d/2,
    d in [-tilt_max_deg, tilt_max_deg]; with the turn too, the turn about z comes first."""
    plain = FramePairs(prepped)
    _check_split(pairs(prepped, tilt_max_deg=3.0, seed=6), plain, "tilt", _ry, 3.0,
                 {"yaw": 0.0, "scale": 1.0, "turn": 0.0})
    both = pairs(prepped, turn_max_deg=2.0, tilt_max_deg=3.0, seed=6)[0]
    ref = plain[0]
    want = ref["src_points"] @ _rz(both["turn"] / 2).T @ _ry(both["tilt"] / 2).T
    torch.testing.assert_close(both["src_points"], want, atol=1e-5, rtol=0)


def test_tilted_pairs_drive_over_a_crest(root):
    """The pose that maps the tilted source onto the tilted target is
    (Ry(-d/2) R Ry(-d/2), Ry(-d/2) t): its pitch is the true one minus d (the simulated
    drive is flat and turns little in a frame, so the angles nearly add), checked through
    the points."""
    item, motion, rot = _split_motion(root, "tilt", _ry)
    pitch = lambda r: float(torch.asin(-r[2, 0]))                         # noqa: E731
    assert pitch(rot) == pytest.approx(pitch(motion[:3, :3]) - item["tilt"], abs=1e-3)


def test_adding_the_tilt_draw_left_the_older_draws_as_they_were(prepped):
    kw = dict(reverse_prob=0.5, yaw_max_deg=10.0, seed=7, scale_max=1.3, turn_max_deg=2.0)
    old, new = pairs(prepped, **kw), pairs(prepped, **kw, tilt_max_deg=1.0)
    for i in range(len(old)):
        assert (old[i]["gap"], old[i]["yaw"], old[i]["scale"], old[i]["turn"]) == (
            new[i]["gap"], new[i]["yaw"], new[i]["scale"], new[i]["turn"])
        assert old[i]["tilt"] == 0.0 != new[i]["tilt"]


def test_augmentation_draws_depend_on_seed_epoch_and_index_only(prepped):
    def draws(ds):
        return [(ds[i]["gap"], ds[i]["yaw"]) for i in range(len(ds))]
    a = pairs(prepped, reverse_prob=0.5, yaw_max_deg=10.0, seed=7)
    b = pairs(prepped, reverse_prob=0.5, yaw_max_deg=10.0, seed=7)
    first = draws(a)
    assert first == draws(a) == draws(b)             # replayable, e.g. in a worker
    assert draws(a)[::-1] == [(a[i]["gap"], a[i]["yaw"]) for i in reversed(range(len(a)))]
    a.set_epoch(1)
    assert draws(a) != first
    a.set_epoch(0)
    assert draws(a) == first
    assert draws(pairs(prepped, reverse_prob=0.5, yaw_max_deg=10.0, seed=8)) != first
    gaps = []
    for epoch in range(30):
        a.set_epoch(epoch)
        gaps += [g for g, _ in draws(a)]
    assert 0.35 < gaps.count(-1) / len(gaps) < 0.65   # 210 draws at p = 0.5


def test_bad_augmentation_values_are_refused(prepped):
    for kw, match in (({"reverse_prob": -0.1}, "reverse_prob"), ({"reverse_prob": 1.5},
                      "reverse_prob"), ({"reverse_prob": "0.5"}, "reverse_prob"),
                      ({"yaw_max_deg": -1.0}, "yaw_max_deg"), ({"yaw_max_deg": 181},
                      "yaw_max_deg"), ({"yaw_max_deg": True}, "yaw_max_deg"),
                      ({"scale_max": 0.9}, "scale_max"), ({"scale_max": 2.5}, "scale_max"),
                      ({"scale_max": None}, "scale_max"), ({"turn_max_deg": -0.5},
                      "turn_max_deg"), ({"turn_max_deg": 11.0}, "turn_max_deg")):
        with pytest.raises(ValueError, match=f"FramePairs: {match} must be a number"):
            pairs(prepped, **kw)


def test_the_augmentation_is_one_frozen_value(prepped):
    aug = Augmentation(reverse_prob=0.5, yaw_max_deg=10)
    with pytest.raises(AttributeError):
        aug.reverse_prob = 1.0
    ds = FramePairs(prepped, augmentation=aug)
    assert ds.augmentation == Augmentation(0.5, 10.0)
    assert type(ds.augmentation.yaw_max_deg) is float        # checked() makes floats
    assert ds.augmentation.active and not FramePairs(prepped).augmentation.active
    with pytest.raises(TypeError, match="FramePairs: augmentation must be an Augmentation"):
        FramePairs(prepped, augmentation={"reverse_prob": 0.5})


def test_collate_pads_loss_clouds_with_masks(prepped):
    ds = FramePairs(prepped)
    items = [ds[0], ds[6]]
    batch = collate_pairs(items)
    assert batch["src_points"].shape == (2, 256, 3)
    sizes = [it["src_loss"].shape[0] for it in items]
    assert batch["src_loss"].shape == (2, max(sizes), 3)
    assert batch["src_mask"].sum(1).tolist() == sizes
    for b, it in enumerate(items):
        m = it["tgt_loss"].shape[0]
        assert torch.equal(batch["tgt_loss"][b, :m], it["tgt_loss"])
        assert batch["tgt_mask"][b].sum() == m
        # padding repeats the last real point and its normal
        assert torch.equal(batch["tgt_loss"][b, m:],
                           it["tgt_loss"][-1].expand(batch["tgt_loss"].shape[1] - m, 3))
    assert batch["seq"].tolist() == [0, 1] and batch["frame"].tolist() == [0, 2]


def test_validation_sequences_skip_the_loss_side(root):
    (name, seq), = open_sequences(root, ["01"], "validation", need_poses=True)
    s = PreprocessedSequence(name, seq, PRE, with_loss=False)
    assert s.loss_points == [] and len(s) == 4
    with pytest.raises(ValueError, match="without loss clouds"):
        FramePairs([s])


def test_sequence_errors_name_the_problem(root, tmp_path):
    with pytest.raises(FileNotFoundError, match="training sequence '42' not found"):
        open_sequences(root, ["00", "42"])
    one = tmp_path / "one"
    one.mkdir()
    write_scan(one / "000000.bin", np.zeros((10, 4), np.float32))
    with pytest.raises(ValueError, match="'one'.*1 frame"):
        open_sequences(tmp_path, ["one"])
    write_scan(one / "000001.bin", np.zeros((10, 4), np.float32))
    with pytest.raises(ValueError, match="no ground-truth poses"):
        open_sequences(tmp_path, ["one"], "validation", need_poses=True)
    (name, seq), = open_sequences(tmp_path, ["one"])
    with pytest.raises(ValueError, match="sequence 'one', frame 0"):
        PreprocessedSequence(name, seq, PRE)
    with pytest.raises(ValueError, match="no sequences"):
        FramePairs([])


def _same(a, b):
    assert torch.equal(a.points, b.points) and torch.equal(a.normals, b.normals)
    assert len(a.loss_points) == len(b.loss_points)
    for x, y in zip(a.loss_points + a.loss_normals, b.loss_points + b.loss_normals):
        assert torch.equal(x, y)
    assert np.array_equal(a.poses, b.poses)


def test_preprocessing_cache_returns_what_preprocessing_computes(root, tmp_path, monkeypatch):
    import unpwc_svdlo.train.pairs as pairs
    (name, seq), = open_sequences(root, ["00"], need_poses=True)
    fresh = PreprocessedSequence(name, seq, PRE, 16)
    first = pairs.preprocessed_sequence(name, seq, PRE, 16, cache_dir=tmp_path / "c")
    _same(first, fresh)
    assert len(list((tmp_path / "c").glob("00-*.pt"))) == 1
    # The second time nothing is preprocessed: the file is read.
    monkeypatch.setattr(pairs, "preprocess", lambda *a, **k: pytest.fail("preprocessed"))
    seen = []
    again = pairs.preprocessed_sequence(name, seq, PRE, 16, cache_dir=tmp_path / "c",
                                        progress=seen.append)
    _same(again, fresh)
    assert seen == [len(seq)]


def test_preprocessing_cache_keys_on_settings_and_files(root, tmp_path):
    from unpwc_svdlo.train.pairs import preprocessed_sequence
    (name, seq), = open_sequences(root, ["01"])
    c = tmp_path / "c"
    preprocessed_sequence(name, seq, PRE, 16, cache_dir=c)
    preprocessed_sequence(name, seq, PRE, 16, cache_dir=c)
    assert len(list(c.glob("*.pt"))) == 1
    other = PreprocessConfig(num_points=128)
    s = preprocessed_sequence(name, seq, other, 16, cache_dir=c)
    assert s.points.shape[1] == 128 and len(list(c.glob("*.pt"))) == 2
    preprocessed_sequence(name, seq, PRE, 8, cache_dir=c)
    v = preprocessed_sequence(name, seq, PRE, 16, with_loss=False, cache_dir=c)
    assert v.loss_points == [] and len(list(c.glob("*.pt"))) == 4
    # A scan rewritten (new modification time) is preprocessed again.
    f = seq.files[2]
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    (name, seq), = open_sequences(root, ["01"])
    preprocessed_sequence(name, seq, PRE, 16, cache_dir=c)
    assert len(list(c.glob("*.pt"))) == 5
    assert not list(c.glob("*.tmp"))


def test_an_unreadable_cache_file_is_computed_again_and_replaced(root, tmp_path):
    from unpwc_svdlo.train.pairs import preprocessed_sequence
    (name, seq), = open_sequences(root, ["01"])
    c = tmp_path / "c"
    good = preprocessed_sequence(name, seq, PRE, 16, cache_dir=c)
    f, = c.glob("*.pt")
    f.write_bytes(b"not a torch file")
    with pytest.warns(UserWarning, match="could not be used"):
        again = preprocessed_sequence(name, seq, PRE, 16, cache_dir=c)
    _same(again, good)
    _same(preprocessed_sequence(name, seq, PRE, 16, cache_dir=c), good)   # rewritten


def test_sequences_without_scan_files_are_not_cached(tmp_path):
    from unpwc_svdlo.train.pairs import preprocessed_sequence

    class Frames:    # a Sequence given as arrays, with no files to key on
        poses = None

        def __init__(self, scans):
            self.scans = scans

        def __len__(self):
            return len(self.scans)

        def __getitem__(self, i):
            return self.scans[i]

    rng = np.random.default_rng(0)
    scans = [np.c_[rng.uniform(-20, 20, (4000, 2)), rng.uniform(-2, 2, (4000, 1)),
                   np.zeros((4000, 1))].astype(np.float32) for _ in range(2)]
    s = preprocessed_sequence("arrays", Frames(scans), PRE, 16, with_loss=False,
                              cache_dir=tmp_path / "c")
    assert len(s) == 2 and not (tmp_path / "c").exists()


# The sensor-side augmentation: dropout, the extra U-drop, range noise, mounting height.

def _rows(cloud: torch.Tensor) -> set:
    return {tuple(r) for r in cloud.tolist()}


def test_dropout_keeps_a_subset_of_the_points_repeated_as_a_sparse_scan_is(prepped):
    """dropout_max: each network cloud's output rows are its own rows (each with its own
    normal), the kept ones in their order and then repeated cyclically, fewer distinct
    rows than the clean cloud; the loss clouds are untouched."""
    ds, plain = pairs(prepped, dropout_max=0.6, seed=3), FramePairs(prepped)
    fractions = []
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        for side in ("src", "tgt"):
            pts, nrm = item[f"{side}_points"], item[f"{side}_normals"]
            clean, clean_n = ref[f"{side}_points"], ref[f"{side}_normals"]
            assert pts.shape == clean.shape
            where = {tuple(r): j for j, r in enumerate(clean.tolist())}
            idx = torch.tensor([where[tuple(r)] for r in pts.tolist()])
            assert torch.equal(nrm, clean_n[idx])
            m = len(set(idx.tolist()))
            assert torch.equal(idx, idx[:m].repeat(len(idx) // m + 1)[:len(idx)])
            assert bool((idx[1:m] > idx[:m - 1]).all())     # the kept rows in their order
            fractions.append(1 - m / len(clean))
        for key in ("src_loss", "tgt_loss", "tgt_loss_normals"):
            assert torch.equal(item[key], ref[key])
    assert all(0.0 <= f <= 0.75 for f in fractions)        # at most 0.6, plus chance
    assert min(fractions) < 0.2 and max(fractions) > 0.3


def test_extra_drop_removes_the_lowest_points_of_both_clouds(prepped):
    """drop_lowest_extra_max: what is left of each network cloud lies above all it lost,
    and it lost at most that fraction of its rows."""
    ds, plain = pairs(prepped, drop_lowest_extra_max=0.4, seed=4), FramePairs(prepped)
    lost_any = False
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        for side in ("src", "tgt"):
            kept, clean = _rows(item[f"{side}_points"]), _rows(ref[f"{side}_points"])
            lost = clean - kept
            assert kept <= clean and len(lost) <= 0.4 * len(clean) + 1
            if lost:
                lost_any = True
                assert min(r[2] for r in kept) >= max(r[2] for r in lost)
    assert lost_any


def test_range_noise_moves_points_along_their_rays_growing_with_range(prepped):
    """range_noise_m: every network point stays on its ray, its range changed by noise of
    standard deviation range_noise_m * r / 20; normals and loss clouds as they were."""
    ds, plain = pairs(prepped, range_noise_m=0.05, seed=2), FramePairs(prepped)
    z = []
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        for side in ("src", "tgt"):
            got, clean = item[f"{side}_points"].double(), ref[f"{side}_points"].double()
            r = clean.norm(dim=1)
            cross = torch.linalg.cross(got, clean).norm(dim=1) / r
            assert float(cross.max()) < 1e-4                  # on the ray
            z.append((got.norm(dim=1) - r) / (0.05 * r / 20))
            assert torch.equal(item[f"{side}_normals"], ref[f"{side}_normals"])
        assert torch.equal(item["src_loss"], ref["src_loss"])
    z = torch.cat(z)
    assert abs(float(z.mean())) < 0.1 and 0.9 < float(z.std()) < 1.1   # 3584 draws of N(0, 1)


def test_height_raises_every_cloud_of_a_pair_by_one_offset(root):
    """height_max_m: the z of every cloud (network and loss) moved by h in [-h_max, h_max];
    the pose that maps the raised source onto the raised target is (R, t + c - R c)."""
    (name, seq), = open_sequences(root, ["00"])
    s = PreprocessedSequence(name, seq, PRE, 16)
    ds, plain = pairs([s], height_max_m=0.5, seed=9), FramePairs([s])
    heights = []
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        h = item["height"]
        assert 0 < abs(h) <= 0.5
        heights.append(h)
        for key in ("src_points", "tgt_points", "src_loss", "tgt_loss"):
            torch.testing.assert_close(item[key], ref[key] + torch.tensor([0.0, 0.0, h]),
                                       atol=1e-5, rtol=0)
        for key in ("src_normals", "tgt_normals", "tgt_loss_normals"):
            assert torch.equal(item[key], ref[key])
    assert min(heights) < 0 < max(heights)
    item = ds[0]
    motion = torch.from_numpy(np.linalg.inv(s.poses[1]) @ s.poses[0])   # frame 0 -> frame 1
    rot, c = motion[:3, :3], torch.tensor([0.0, 0.0, item["height"]], dtype=torch.float64)
    want = s.points[0].double() @ rot.T + motion[:3, 3] + c
    got = item["src_points"].double() @ rot.T + motion[:3, 3] + c - rot @ c
    torch.testing.assert_close(got, want, atol=1e-4, rtol=0)
    assert collate_pairs([ds[0], plain[0]])["height"].tolist() == [item["height"], 0.0]


def test_adding_the_sensor_side_draws_left_the_older_draws_as_they_were(prepped):
    kw = dict(reverse_prob=0.5, yaw_max_deg=10.0, seed=7, scale_max=1.3, turn_max_deg=2.0,
              tilt_max_deg=1.0)
    old = pairs(prepped, **kw)
    new = pairs(prepped, **kw, dropout_max=0.3, drop_lowest_extra_max=0.1, range_noise_m=0.02,
                height_max_m=0.2)
    keys = ("gap", "yaw", "scale", "turn", "tilt")
    for i in range(len(old)):
        assert [old[i][k] for k in keys] == [new[i][k] for k in keys]
        assert old[i]["height"] == 0.0 != new[i]["height"]


def test_sensor_side_draws_replay_and_change_with_the_epoch(prepped):
    kw = dict(dropout_max=0.5, drop_lowest_extra_max=0.2, range_noise_m=0.05, seed=11)
    a, b = pairs(prepped, **kw), pairs(prepped, **kw)
    assert torch.equal(a[3]["src_points"], b[3]["src_points"])
    first = a[3]["tgt_points"].clone()
    a.set_epoch(2)
    assert not torch.equal(a[3]["tgt_points"], first)
    a.set_epoch(0)
    assert torch.equal(a[3]["tgt_points"], first)


def test_bad_sensor_side_values_are_refused(prepped):
    for kw in ({"dropout_max": 0.95}, {"dropout_max": -0.01}, {"drop_lowest_extra_max": 0.7},
               {"range_noise_m": 0.5}, {"range_noise_m": None}, {"height_max_m": 2.0},
               {"height_max_m": False}):
        with pytest.raises(ValueError, match=f"FramePairs: {next(iter(kw))} must be a number"):
            pairs(prepped, **kw)


@pytest.mark.cuda
def test_sensor_side_draws_are_the_same_on_the_gpu(root):
    """The draws come from a CPU generator: clouds kept on the GPU get the very same
    dropout, extra drop and noise."""
    (name, seq), = open_sequences(root, ["00"])
    cpu = PreprocessedSequence(name, seq, PRE, 16)
    gpu = PreprocessedSequence.from_state(name, cpu.state(), cpu.poses, "cuda")
    kw = dict(dropout_max=0.5, drop_lowest_extra_max=0.2, range_noise_m=0.05,
              height_max_m=0.3, seed=1)
    a, b = pairs([cpu], **kw)[2], pairs([gpu], **kw)[2]
    for key in ("src_points", "src_normals", "tgt_points", "tgt_loss"):
        assert b[key].device.type == "cuda"
        torch.testing.assert_close(b[key].cpu(), a[key], atol=1e-5, rtol=0)

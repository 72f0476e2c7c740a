"""Frame pairs: preprocessing once, pair indexing, padded collation, sequence errors."""

import numpy as np
import pytest
import torch

from unpwc_svdlo.data import PreprocessConfig, open_sequence, prepare_for_loss, preprocess
from unpwc_svdlo.data.scans import write_scan
from unpwc_svdlo.data.simulate import simulate
from unpwc_svdlo.train import FramePairs, PreprocessedSequence, collate_pairs, loss_normals
from unpwc_svdlo.train.pairs import open_sequences

PRE = PreprocessConfig(num_points=256)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=5, seed=1)
    simulate(out, seq="01", frames=4, seed=2)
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

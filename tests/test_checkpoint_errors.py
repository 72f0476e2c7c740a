"""A file that is not a checkpoint: one line naming the file, what was expected and why,
from ``load_weights``, ``Odometry(weights=...)`` and ``unpwc-svdlo run --weights``."""

import fractions
import zipfile

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from unpwc_svdlo import Odometry
from unpwc_svdlo.cli import app
from unpwc_svdlo.data import simulate
from unpwc_svdlo.loading import load_weights
from unpwc_svdlo.model import ModelConfig, UnPWCSVDLO

TINY = ModelConfig(num_points=(256, 64, 32, 16), width=0.125, conv_k=8, cost_k=8,
                   predictor_k=8, context_points=8)
EXPECTED = ("is not a unpwc_svdlo checkpoint (expected a file written by torch.save with "
            "'config' and 'model' entries): ")


def tiny_state():
    torch.manual_seed(0)
    return UnPWCSVDLO(TINY).state_dict()


def good_checkpoint(path):
    torch.save({"config": {"model": TINY.to_dict()}, "model": tiny_state()}, path)


def write_random(path):
    path.write_bytes(b"\x13" + np.random.default_rng(0).bytes(999))


def write_zip(path):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("notes.txt", "a zip archive, but not torch.save's")


def write_truncated(path):
    good_checkpoint(path)
    raw = path.read_bytes()
    path.write_bytes(raw[:len(raw) // 2])


# (what the file is, how to write it, words of the reason after EXPECTED)
CASES = [
    ("random bytes", write_random, "neither a zip archive nor a pickle"),
    ("a text file", lambda p: p.write_text("step,loss\n1,0.5\n"),
     "neither a zip archive nor a pickle, the formats torch.save writes (it begins with "
     "b'step,los')"),
    ("an empty file", lambda p: p.write_bytes(b""), "the file is empty"),
    ("a zip that is not a checkpoint", write_zip, "torch.load failed (RuntimeError:"),
    ("a truncated checkpoint", write_truncated, "torch.load failed (RuntimeError:"),
    ("a pickle of objects weights_only refuses",
     lambda p: torch.save({"config": fractions.Fraction(1, 3)}, p),
     "torch.load failed (UnpicklingError: Unsupported global"),
    ("a tensor", lambda p: torch.save(torch.zeros(3), p), "it holds a Tensor, not a dict"),
    ("a dict without the entries", lambda p: torch.save({"epoch": 3, "optimizer": {}}, p),
     "its dict has no 'config' and no 'model' entry (keys: epoch, optimizer)"),
    ("a config without the network's",
     lambda p: torch.save({"config": {"train": {}}, "model": tiny_state()}, p),
     "its 'config' entry holds no 'model' dict"),
    ("a model entry that is no state dict",
     lambda p: torch.save({"config": {"model": TINY.to_dict()}, "model": [1, 2]}, p),
     "its 'model' entry is not a state dict"),
    ("a config the network does not know",
     lambda p: torch.save({"config": {"model": {"layers": 3}}, "model": tiny_state()}, p),
     "its 'config' -> 'model' entry is not a network configuration (ModelConfig: unknown "
     "keys ['layers'])"),
]
IDS = [c[0] for c in CASES]


def one_line(err, path, reason):
    msg = str(err)
    assert "\n" not in msg and len(msg) < 400, msg
    assert msg.startswith(f"weights: {path} {EXPECTED}"), msg
    assert reason in msg, msg


@pytest.mark.parametrize("what, write, reason", CASES, ids=IDS)
def test_load_weights_says_what_is_wrong_in_one_line(tmp_path, what, write, reason):
    path = tmp_path / "x.pt"
    write(path)
    with pytest.raises(ValueError) as info:
        load_weights(path)
    one_line(info.value, path, reason)
    with pytest.raises(ValueError) as info:
        Odometry(weights=path, device="cpu")
    one_line(info.value, path, reason)


def test_a_state_dict_that_does_not_fit_its_network(tmp_path):
    state = tiny_state()
    first = sorted(state)[0]
    del state[first]
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "other.pt"
    torch.save({"config": {"model": TINY.to_dict()}, "model": state}, path)
    with pytest.raises(ValueError) as info:
        Odometry(weights=path, device="cpu")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"weights: {path}: the state dict does not fit")
    assert f"1 missing (first {first!r})" in msg and "1 unexpected (first 'extra.weight')" in msg
    bigger = ModelConfig(**{**TINY.to_dict(), "width": 0.25})
    with pytest.raises(ValueError, match=r"the \(config, state_dict\) pair: .* of another "
                                         r"shape \(first "):
        Odometry(weights=(bigger, tiny_state()), device="cpu")


def test_a_good_checkpoint_still_loads(tmp_path):
    good_checkpoint(tmp_path / "good.pt")
    cfg, state = load_weights(tmp_path / "good.pt")
    assert cfg == TINY and set(state) == set(tiny_state())


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate(out, seq="00", frames=3, seed=1, scene="legacy-street")
    return out


@pytest.mark.parametrize("what, write, reason", [CASES[1], CASES[4], CASES[7]],
                         ids=[IDS[1], IDS[4], IDS[7]])
def test_run_weights_gives_one_error_line(root, tmp_path, what, write, reason):
    path = tmp_path / "x.pt"
    write(path)
    r = CliRunner().invoke(app, ["run", "--data", str(root), "--seq", "00", "--out",
                                 str(tmp_path / "out"), "--weights", str(path), "--device",
                                 "cpu", "--no-progress"])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1, r.output
    assert lines[0].startswith(f"error: run: weights: {path} {EXPECTED}") and reason in lines[0]
    assert not (tmp_path / "out").exists()

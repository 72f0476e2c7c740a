"""scripts/make_sim_data.py: the simulated split that training, validation and test use."""

import pytest

from script_runs import load_script


@pytest.fixture(scope="module")
def sim():
    return load_script("make_sim_data")


def test_roles_are_disjoint_and_known(sim):
    train = set(sim.TRAIN) | set(sim.TRAIN_MORE)
    val, test = set(sim.VAL), set(sim.TEST)
    assert not train & val and not train & test and not val & test
    assert train | val | test <= set(sim.SPLIT)
    assert len(sim.TRAIN_MORE) == len(set(sim.TRAIN_MORE)) == 72
    assert all(sim.SPLIT[s] == (300, "legacy-street") for s in sim.TRAIN_MORE)
    assert all(sim.SPLIT[s] == (400, "legacy-street") for s in sim.TEST)
    assert sim.SPLIT["12"][1] == "legacy-tunnel"   # the degeneracy check, in no role


def test_unknown_sequence_is_a_clear_error(sim, tmp_path):
    with pytest.raises(SystemExit) as err:
        sim.main([str(tmp_path), "--only", "07,99", "--workers", "1"])
    assert "unknown sequences ['99']" in str(err.value)
    assert not any(tmp_path.iterdir())   # nothing written before the check

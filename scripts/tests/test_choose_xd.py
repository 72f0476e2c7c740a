"""scripts/choose_xd.py: per model, the weights with the lowest mean validation t_rel, among
single-pass, unrefined, unadapted methods that scored every street."""

import json
import math
import subprocess
import sys

import pytest

from script_runs import SCRIPTS, load_script

choose_xd = load_script("choose_xd")


def _results(rows):
    out = {"_machine": "x"}
    for method, per in rows.items():
        for seq, t in per.items():
            out[f"{method}/{seq}"] = {"t_rel": t}
    return out


def test_picks_the_lowest_mean_per_model_and_ignores_what_does_not_compete():
    res = _results({
        "default": {"a": 10.0, "b": 30.0},            # mean 20
        "default_e001": {"a": 4.0, "b": 8.0},         # mean 6: chosen
        "default_e002": {"a": 1.0},                   # misses street b: out
        "default_e003": {"a": 1.0, "b": math.nan},    # not finite: out
        "default_e001@2": {"a": 0.1, "b": 0.1},       # two passes: not a candidate
        "default_e001+adapt": {"a": 0.1, "b": 0.1},   # adapted: not a candidate
        "defaults": {"a": 0.1, "b": 0.1},             # another name: not the default model
        "lite": {"a": 3.0, "b": 5.0},                 # mean 4: chosen
        "lite_e001": {"a": 5.0, "b": 5.0},
        "po2pl": {"a": 0.5, "b": 0.5},
    })
    res["real/lite"] = {"poses": []}
    got = choose_xd.choose(res)
    assert got["default"]["method"] == "default_e001" and got["default"]["mean_t_rel"] == 6.0
    assert set(got["default"]["candidates"]) == {"default", "default_e001"}
    assert got["lite"] == {"method": "lite", "mean_t_rel": 4.0,
                           "candidates": {"lite": 4.0, "lite_e001": 5.0}}


def test_no_candidate_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no lite weights scored every validation street"):
        choose_xd.choose(_results({"default": {"a": 1.0}}))
    path = tmp_path / "cross_domain.json"
    path.write_text(json.dumps(_results({"default": {"a": 1.0}, "lite": {"a": 2.0}})))
    out = subprocess.run([sys.executable, str(SCRIPTS / "choose_xd.py"), str(path)],
                         capture_output=True, text=True, check=True).stdout
    assert json.loads(out)["lite"]["method"] == "lite"


def test_models_limits_the_choice_and_a_bad_model_is_a_clear_error(tmp_path):
    res = _results({"lite": {"a": 3.0}, "lite_e001": {"a": 1.0}})
    assert set(choose_xd.choose(res, ["lite"])) == {"lite"}
    with pytest.raises(SystemExit, match="models must be some of default, lite; got \\['big'\\]"):
        choose_xd.choose(res, ["big"])
    path = tmp_path / "cross_domain.json"
    path.write_text(json.dumps(res))
    out = subprocess.run([sys.executable, str(SCRIPTS / "choose_xd.py"), str(path), "--models", "lite"],
                         capture_output=True, text=True, check=True).stdout
    assert json.loads(out) == {"lite": {"method": "lite_e001", "mean_t_rel": 1.0,
                                        "candidates": {"lite": 3.0, "lite_e001": 1.0}}}

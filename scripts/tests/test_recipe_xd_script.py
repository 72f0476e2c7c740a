"""scripts/recipe_xd.sh refuses what it cannot run before it builds, simulates or writes."""

import os
import subprocess

from script_runs import SCRIPTS

RECIPE = SCRIPTS / "recipe_xd.sh"


def recipe(tmp_path, *args, **env):
    return subprocess.run(["bash", str(RECIPE), *args], cwd=tmp_path, capture_output=True,
                          text=True, env={**os.environ, **env}, timeout=60)


def test_an_unknown_stage_is_refused_in_one_line_before_anything_is_written(tmp_path):
    r = recipe(tmp_path, str(tmp_path / "out"), STAGE="simulate")
    assert r.returncode == 2
    assert r.stderr.strip() == "STAGE=simulate: not one of sim, train, score"
    assert list(tmp_path.iterdir()) == []          # no output folder, no runs/


def test_the_output_folder_is_required(tmp_path):
    r = recipe(tmp_path, STAGE="sim")
    assert r.returncode != 0 and "usage: STAGE=sim|train|score" in r.stderr
    assert list(tmp_path.iterdir()) == []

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


def test_a_name_aug_run_trains_that_model_with_the_sensor_side_augmentation(tmp_path):
    """RUNS="default default_aug": two training runs from the default model's recipe and
    weights, the second with the four sensor-side fields added (a stand-in python on PATH
    records the training commands and skips the simulation and the export)."""
    import sys
    calls = tmp_path / "calls.txt"
    fake = tmp_path / "bin" / "python"
    fake.parent.mkdir()
    fake.write_text(f"""#!/bin/bash
case "$1" in
  scripts/make_sim_data.py) exit 0;;
  -) cat > /dev/null; exit 0;;
  -m) if [ "$2" = unpwc_svdlo.train ]; then echo "$*" >> {calls}; exit 0; fi;;
esac
exec {sys.executable} "$@"
""")
    fake.chmod(0o755)
    r = recipe(tmp_path, str(tmp_path / "out"), STAGE="train", DEVICE="cpu",
               RUNS="default default_aug", TRAIN_SEQS="a", VAL_SEQS="b",
               PATH=f"{fake.parent}:{os.environ['PATH']}")
    assert r.returncode == 0, r.stderr
    # the runs train side by side, so the order of the recorded lines is not fixed
    by_out = {}
    for line in calls.read_text().splitlines():
        args = line.split()
        by_out[args[args.index("--out") + 1]] = line
    assert sorted(by_out) == ["runs/default", "runs/default_aug"]
    plain, aug = by_out["runs/default"], by_out["runs/default_aug"]
    for line in (plain, aug):
        args = line.split()
        assert args[args.index("--config") + 1] == "src/unpwc_svdlo/weights/default_config.json"
        assert args[args.index("--init") + 1] == "src/unpwc_svdlo/weights/default.pt"
        assert args[args.index("--train-seqs") + 1] == "a"
    extra = ["dropout_max=0.5", "drop_lowest_extra_max=0.15", "range_noise_m=0.03",
             "height_max_m=0.3"]
    assert all(f"--set {e}" in aug for e in extra)
    assert not any(e.split("=")[0] in plain for e in extra)

"""The simulated data sets: every sequence's name, role, scene family, sensor, length and
seed, fixed so that every machine writes the same data.

``legacy``: the original simulator's analogue of KITTI odometry, on which the shipped
weights were trained and scored in-domain (sequences ``00``-``90``: 00-06 and 19-90 train,
11 and 13-18 validate, 07-10 test, 12 a tunnel for the degeneracy check).

``cross-domain``: the randomised simulator, split so that the test sequences come from a
scene family and a sensor that no training or validation sequence uses:

- held-out family: ``suburban``; held-out sensor: ``hdl32``;
- train: the other five families with the other four sensors, many short drives;
- val: every seen family but the tunnel with every seen sensor, one drive each, with their
  own seeds (choose checkpoints and settings here, never on test);
- test: the held-out family with seen sensors (leave one family out), seen families with
  the held-out sensor (leave one sensor out), and both held out at once; every test drive is
  at least 200 m so that the KITTI metric applies. The tunnel's test drive is scored apart.

Half of the sequences (drawn from the seed) write motion-compensated scans, half raw ones.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

HELD_OUT_SCENE = "suburban"
HELD_OUT_SENSOR = "hdl32"
TRAIN_SCENES = ("urban", "highway", "rural", "parking", "tunnel")
TRAIN_SENSORS = ("vlp16", "hdl64", "os64", "os128")
ROLES = ("train", "val", "test", "other")


@dataclass(frozen=True)
class SeqSpec:
    name: str
    role: str
    scene: str
    frames: int
    seed: int
    sensor: str = "hdl64"
    motion_compensated: bool = False

    def config(self):
        """The :class:`~unpwc_svdlo.data.simulate.SimConfig` of this sequence."""
        from unpwc_svdlo.data.simulate import SimConfig

        return SimConfig(frames=self.frames, seed=self.seed, scene=self.scene,
                         sensor=self.sensor, motion_compensated=self.motion_compensated)

    def as_dict(self) -> dict:
        return asdict(self)


def _legacy() -> dict:
    def spec(i, role, frames, scene="legacy-street"):
        name = f"{i:02d}"
        return name, SeqSpec(name, role, scene, frames, 1000 + i)

    out = dict(spec(i, "train", 300) for i in range(7))
    out.update(spec(i, "test", 400) for i in range(7, 11))
    out.update([spec(11, "val", 150), spec(12, "other", 200, "legacy-tunnel"),
                spec(13, "val", 150), spec(14, "val", 150)])
    out.update(spec(i, "val", 300) for i in range(15, 19))
    out.update(spec(i, "train", 300) for i in range(19, 91))
    return dict(sorted(out.items()))


# Frames of each test drive: 200 m or more at the family's speeds, with more for the drives
# whose stops keep them short (scripts/tests/test_make_sim_data_script.py checks every test
# drive's distance with simulate.drive_metres).
_TEST_FRAMES = {"urban": 420, "suburban": 330, "highway": 140, "rural": 220, "parking": 600,
                "tunnel": 160}
_LONGER = {"test-suburban-hdl64-00": 364, "test-urban-hdl32-00": 463,
           # validation drives of 130 m or more, so that their KITTI figures are segment
           # ones (a short, slow drive's frame-to-frame t_rel divides by millimetres)
           "val-urban-vlp16-00": 350, "val-urban-hdl64-01": 264, "val-parking-os128-00": 264,
           "val-parking-vlp16-01": 403, "val-urban-os64-02": 280,
           "val-parking-hdl64-02": 340, "val-parking-os64-03": 320}
# Mean distance of one drive of each family at its frame count (for the training mix).
_TRAIN_FRAMES = {"urban": 120, "highway": 80, "rural": 100, "parking": 150, "tunnel": 80}


def _cross_domain() -> dict:
    out = {}
    rng = np.random.default_rng(20261223)

    def add(role, scene, sensor, frames, k):
        name = f"{role}-{scene}-{sensor}-{k:02d}"
        seed = int(rng.integers(1 << 31))
        comp = bool(rng.random() < 0.5)
        out[name] = SeqSpec(name, role, scene, _LONGER.get(name, frames), seed, sensor, comp)

    # Train: every seen family with every seen sensor, four drives each (80 sequences;
    # fewer tunnels: two each).
    for scene in TRAIN_SCENES:
        for sensor in TRAIN_SENSORS:
            for k in range(2 if scene == "tunnel" else 4):
                add("train", scene, sensor, _TRAIN_FRAMES[scene], k)
    # Val: two drives of every seen family but the tunnel, the sensors in turn.
    for j, scene in enumerate(TRAIN_SCENES[:4]):
        for k in range(2):
            add("val", scene, TRAIN_SENSORS[(j + k) % 4], 150, k)
    # Test: leave the family out, leave the sensor out, both.
    for sensor in ("hdl64", "vlp16", "os128"):
        add("test", HELD_OUT_SCENE, sensor, _TEST_FRAMES[HELD_OUT_SCENE], 0)
    for scene in ("urban", "rural", "highway"):
        add("test", scene, HELD_OUT_SENSOR, _TEST_FRAMES[scene], 0)
    add("test", HELD_OUT_SCENE, HELD_OUT_SENSOR, _TEST_FRAMES[HELD_OUT_SCENE], 0)
    add("other", "tunnel", HELD_OUT_SENSOR, _TEST_FRAMES["tunnel"], 0)
    # Val, second round: each of those families with the two sensors the first round left
    # out, so that every seen family (but the tunnel) and seen sensor has one validation
    # drive; drawn last, so that every earlier sequence keeps its seed.
    for j, scene in enumerate(TRAIN_SCENES[:4]):
        for k in range(2, 4):
            add("val", scene, TRAIN_SENSORS[(j + k) % 4], 150, k)
    return out


SPLITS = {"legacy": _legacy(), "cross-domain": _cross_domain()}


def split(name: str) -> dict:
    """``{sequence name: SeqSpec}`` of the split ``name`` (one of :data:`SPLITS`)."""
    if name not in SPLITS:
        raise ValueError(f"splits: unknown split {name!r}; known: {', '.join(SPLITS)}")
    return SPLITS[name]


def names(name: str, role: str) -> list:
    """The sequence names of one role (``train``, ``val``, ``test``, ``other``) of a split."""
    if role not in ROLES:
        raise ValueError(f"splits: role must be one of {', '.join(ROLES)}, got {role!r}")
    return [k for k, v in split(name).items() if v.role == role]


def write_sequence(root, spec: SeqSpec):
    """Simulate ``spec`` and write it under ``root`` in the KITTI layout, unless its last
    scan is already there. Returns its manifest entry (the spec, metres driven, what the
    simulator drew, seconds taken), or None when it was already written."""
    from unpwc_svdlo.data.simulate import simulate_sequence, write_kitti_layout

    done = Path(root) / "sequences" / spec.name / "velodyne" / f"{spec.frames - 1:06d}.bin"
    if done.exists():
        return None
    t0 = time.perf_counter()
    result = simulate_sequence(spec.config())
    write_kitti_layout(root, spec.name, *result)
    return {**spec.as_dict(), "metres": result.info["metres"], "drawn": result.info,
            "seconds": round(time.perf_counter() - t0, 1)}

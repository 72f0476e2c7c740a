"""The lidar simulator: every scene family and sensor builds and casts, the output is exactly
reproducible from the seed, scans agree with the ground-truth poses, the sensor effects do
what they claim, and bad options fail with one line naming the field."""

import math

import numpy as np
import pytest
import torch

from unpwc_svdlo import ops
from unpwc_svdlo.data import KittiSequence
from unpwc_svdlo.data.simulate import (LEGACY_SCENES, SCENES, SENSORS, SimConfig, choices,
                                       simulate, simulate_sequence)
from unpwc_svdlo.data.simulate import legacy
from unpwc_svdlo.data.simulate.road import _value_noise
from unpwc_svdlo.data.simulate.sensors import mount

FAMILIES = [s for s in SCENES if s not in LEGACY_SCENES]


@pytest.mark.parametrize("sensor", list(SENSORS))
@pytest.mark.parametrize("scene", FAMILIES)
def test_every_scene_and_sensor_builds_and_casts(scene, sensor):
    scans, poses, stamps = r = simulate_sequence(
        SimConfig(frames=2, seed=5, scene=scene, sensor=sensor, azimuth_steps=180))
    model = SENSORS[sensor]
    assert len(scans) == 2 and poses.shape == (2, 4, 4) and np.allclose(stamps, [0.0, 0.1])
    for scan in scans:
        assert scan.dtype == np.float32 and scan.shape[1] == 4
        # Most rays return; never more points than rays.
        assert 0.3 * model.beams * 180 < len(scan) <= model.beams * 180
        rng = np.linalg.norm(scan[:, :3], axis=1)
        assert rng.max() < model.max_range + 1.0 and rng.min() > model.min_range - 0.5
        assert np.all((scan[:, 3] >= 0) & (scan[:, 3] < 1))
        assert np.isfinite(scan).all()
    assert r.info["scene"] == scene and r.info["beams"] == model.beams
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    rot = poses[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.tile(np.eye(3), (2, 1, 1)),
                               atol=1e-12)


def test_the_sequence_is_a_function_of_its_seed():
    cfg = SimConfig(frames=3, seed=11, scene="urban", sensor="os64", azimuth_steps=256)
    a, b = simulate_sequence(cfg), simulate_sequence(cfg)
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0]))
    assert np.array_equal(a[1], b[1]) and a.info == b.info
    c = simulate_sequence(SimConfig(frames=3, seed=12, scene="urban", sensor="os64",
                                    azimuth_steps=256))
    assert not np.array_equal(a[1], c[1])


def test_frames_cast_in_worker_processes_are_the_same_bit_for_bit():
    """workers=2 splits the frames into two runs cast in processes of their own, each drawing
    the world again from the config: the scans, poses and drawn parameters equal one
    process's; a bad worker count is refused in one line."""
    cfg = SimConfig(frames=5, seed=4, scene="suburban", sensor="vlp16", azimuth_steps=180)
    one, two = simulate_sequence(cfg), simulate_sequence(cfg, workers=2)
    assert len(two[0]) == 5 and all(np.array_equal(x, y) for x, y in zip(one[0], two[0]))
    assert np.array_equal(one[1], two[1]) and np.array_equal(one[2], two[2])
    assert one.info == two.info
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="workers must be an int >= 1"):
            simulate_sequence(cfg, workers=bad)


def test_legacy_scenes_are_the_original_simulator():
    # Point counts and coordinate sums of the original simulator (the code the shipped weights
    # were trained on), recorded when it became the legacy scenes: they must not move.
    want = {"legacy-street": ([17266, 17281, 17295], 7.953371e+05),
            "legacy-tunnel": ([17332, 17331, 17335], 7.780028e+05)}
    for scene, (counts, total) in want.items():
        scans, poses, _ = simulate_sequence(SimConfig(frames=3, seed=3, azimuth_steps=300,
                                                      scene=scene))
        assert [len(s) for s in scans] == counts
        assert abs(sum(float(np.abs(s[:, :3].astype(np.float64)).sum()) for s in scans)
                   - total) < 1.0
        old = legacy.simulate_sequence(legacy.SimConfig(frames=3, seed=3, azimuth_steps=300,
                                                        scene=scene.split("-")[1]))
        assert all(np.array_equal(x, y) for x, y in zip(scans, old[0]))


def _world(scan, pose):
    return scan[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def _static_misfit(scans, poses, step=1):
    """Median nearest-neighbour distance (m) from frame k+step's points, put into frame k by
    the ground truth, to frame k's points (static scene: no traffic)."""
    out = []
    for k in range(0, len(scans) - step):
        a = torch.from_numpy(_world(scans[k], np.eye(4)).astype(np.float32))
        rel = np.linalg.inv(poses[k]) @ poses[k + step]
        b = torch.from_numpy(_world(scans[k + step], rel).astype(np.float32))
        d, _ = ops.knn(b[None].contiguous(), a[None].contiguous(), 1)
        out.append(float(d.sqrt().median()))
    return float(np.median(out))


def test_ground_truth_poses_register_the_scans_and_the_sweep_distorts_raw_ones():
    kw = dict(frames=4, seed=2, scene="highway", sensor="hdl64", azimuth_steps=720,
              traffic=0.0, weather=0.0, calibrated=True)
    raw = simulate_sequence(SimConfig(**kw))
    comp = simulate_sequence(SimConfig(**kw, motion_compensated=True))
    np.testing.assert_array_equal(raw[1], comp[1])
    speed = np.linalg.norm(raw[1][1, :3, 3]) * 10
    assert speed > 15.0          # a highway drive: about 2 m of travel within a sweep
    # Compensated scans agree with the ground truth to the scale of noise and sampling.
    fit = _static_misfit(comp[0], comp[1])
    assert fit < 0.12, fit
    # The same returns, raw: each point sits in the sensor frame of its own firing time, off
    # its compensated place by the distance driven since mid-sweep, up to half a sweep's.
    a, b = raw[0][2][:, :3].astype(np.float64), comp[0][2][:, :3].astype(np.float64)
    assert a.shape == b.shape
    off = np.linalg.norm(a - b, axis=1)
    az = np.arctan2(a[:, 1], a[:, 0])
    ahead, behind = np.abs(az) < 0.05, np.abs(az) > math.pi - 0.05
    assert np.median(off[ahead]) < 0.05
    np.testing.assert_allclose(np.median(off[behind]), speed * 0.05, rtol=0.15)


def test_the_ground_is_not_a_plane_and_sits_where_the_sensor_is_mounted():
    scans, poses, _ = r = simulate_sequence(SimConfig(
        frames=2, seed=4, scene="rural", sensor="hdl64", azimuth_steps=720, traffic=0.0,
        weather=0.0, mount_height=1.9, mount_pitch_deg=0.0, calibrated=True,
        motion_compensated=True))
    pts = scans[0][:, :3].astype(np.float64)
    near = pts[(np.linalg.norm(pts[:, :2], axis=1) < 8) & (np.abs(pts[:, 1]) < 2.5)]
    assert abs(np.median(near[:, 2]) + 1.9) < 0.15           # the road under the car
    # A plane fitted to the ground within 30 m leaves centimetres, not millimetres: camber,
    # grades, ditches and roughness at several scales.
    ground = pts[(np.linalg.norm(pts[:, :2], axis=1) < 30) & (pts[:, 2] < -1.0)]
    a = np.c_[ground[:, :2], np.ones(len(ground))]
    res = ground[:, 2] - a @ np.linalg.lstsq(a, ground[:, 2], rcond=None)[0]
    assert 0.02 < np.std(res) < 0.5, np.std(res)


def test_value_noise_is_smooth_bounded_and_world_anchored():
    rng = np.random.default_rng(0)
    p = rng.uniform(-50, 50, (5000, 2))
    v = _value_noise(p, 7)
    assert np.all(np.abs(v) <= 1.0) and v.std() > 0.2
    np.testing.assert_array_equal(v, _value_noise(p, 7))           # same place, same value
    assert not np.allclose(v, _value_noise(p, 8))
    step = np.abs(_value_noise(p + 0.01, 7) - v)
    assert step.max() < 0.1                                        # continuous


def test_calibration_errors_and_mounting_are_drawn_per_unit():
    model = SENSORS["hdl64"]
    a = mount(model, np.random.default_rng(0))
    b = mount(model, np.random.default_rng(1))
    assert 1.4 <= a.height <= 2.2 and abs(math.degrees(a.pitch)) <= 2.0
    assert not np.allclose(a.elevation_true, b.elevation_true)
    err = np.degrees(a.elevation_true - a.elevation)
    assert 0.005 < np.std(err) < 0.1
    ideal = mount(model, np.random.default_rng(0), calibrated=True, height=1.73, pitch_deg=0)
    assert np.array_equal(ideal.elevation_true, ideal.elevation) and ideal.height == 1.73
    # Columns sweep clockwise from behind and face forward at mid-sweep.
    az, t = ideal.azimuth(), ideal.column_time()
    assert np.all(np.diff(az) < 0) and abs(az[len(az) // 2]) < 0.01
    assert abs(t[len(t) // 2]) < 0.01 and t[0] < 0 < t[-1]


def test_weather_and_traffic_change_the_scan():
    kw = dict(frames=2, seed=8, scene="urban", sensor="hdl32", azimuth_steps=360)
    clear = simulate_sequence(SimConfig(**kw, weather=0.0, traffic=1.0))[0][1]
    fog = simulate_sequence(SimConfig(**kw, weather=0.5, traffic=1.0))[0][1]
    assert 0.35 * len(clear) < len(fog) < 0.65 * len(clear)   # about half lost
    busy = simulate_sequence(SimConfig(**kw, weather=0.0, traffic=3.0))
    empty = simulate_sequence(SimConfig(**kw, weather=0.0, traffic=0.0))
    assert busy.info["objects"]["movers"] > empty.info["objects"]["movers"] == 0


def test_drives_vary_speed_and_stay_within_the_family_limits():
    for scene, hi in (("highway", 25.5), ("parking", 9.0), ("urban", 15.0)):
        r = simulate_sequence(SimConfig(frames=30, seed=3, scene=scene, sensor="vlp16",
                                        azimuth_steps=32))
        speed = np.linalg.norm(np.diff(r[1][:, :3, 3], axis=0), axis=1) * 10
        assert speed.max() < hi, (scene, speed.max())


@pytest.mark.parametrize("scene", FAMILIES)
def test_drives_are_smooth_and_the_road_never_comes_back_near_itself(scene):
    from unpwc_svdlo.data.simulate import _drive

    for seed in range(3):
        cfg = SimConfig(frames=300, seed=seed, scene=scene, sensor="vlp16", azimuth_steps=32)
        *_, layout, road, _, path = _drive(cfg)
        # The heading stays within 90 degrees of the start's: no loops, no U-turns.
        assert np.abs(road.heading).max() <= math.pi / 2 + 1e-6
        # The body follows a road surface: no jumps of height, pitch or roll.
        assert np.degrees(np.abs(path.ypr[:, 1:])).max() < 8.0, (scene, seed)
        speed = np.linalg.norm(np.diff(path.xyz, axis=0), axis=1) * 200.0
        assert speed.max() < layout.style.cruise[1] * 1.2, (scene, seed, speed.max())


def test_written_layout_reads_back_with_its_manifest(tmp_path):
    folder = simulate(tmp_path, "03", frames=3, seed=1, scene="suburban", sensor="vlp16",
                      azimuth_steps=200)
    seq = KittiSequence(tmp_path, "03")
    scans, poses, stamps = simulate_sequence(SimConfig(frames=3, seed=1, scene="suburban",
                                                       sensor="vlp16", azimuth_steps=200))
    assert len(seq) == 3 and (folder / "calib.txt").is_file()
    np.testing.assert_array_equal(seq[1], scans[1])
    np.testing.assert_allclose(seq.poses, poses, atol=1e-6)
    np.testing.assert_allclose(seq.timestamps, stamps, atol=1e-6)


@pytest.mark.parametrize("field, value, words", [
    ("scene", "street", "scene must be one of"),
    ("sensor", "hdl65", "sensor must be one of"),
    ("frames", 1, "frames must be"),
    ("hz", 0.0, "hz must be"),
    ("azimuth_steps", 4, "azimuth_steps must be"),
    ("traffic", -1.0, "traffic must be"),
    ("weather", 1.5, "weather must be"),
    ("mount_height", 9.0, "mount_height must be"),
    ("mount_pitch_deg", 30.0, "mount_pitch_deg must be"),
])
def test_bad_options_give_one_clear_line(field, value, words):
    with pytest.raises(ValueError) as err:
        simulate_sequence(SimConfig(**{field: value}))
    msg = str(err.value)
    assert msg.startswith("simulate: ") and words in msg and "\n" not in msg


def test_choices_list_every_scene_and_sensor():
    c = choices()
    assert set(c["scenes"]) == set(SCENES) and set(c["sensors"]) == set(SENSORS)
    assert all(isinstance(v, str) and v for t in c.values() for v in t.values())


def test_a_lane_change_never_slides_the_car_sideways_at_rest():
    """A drive whose lane change falls on a stop (the cross-domain validation street
    val-urban-hdl64-01): the car turned by 85 degrees in two frames while standing still
    when the change ran on the wall clock. Now it turns at most a car's rate and its
    sideways motion stays a small fraction of its forward motion."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    from unpwc_svdlo.data.splits import split

    cfg = dataclasses.replace(split("cross-domain")["val-urban-hdl64-01"].config(),
                              azimuth_steps=60)
    poses = simulate_sequence(cfg)[1]
    rel = np.linalg.inv(poses[:-1]) @ poses[1:]
    turn = np.degrees(np.linalg.norm(Rotation.from_matrix(rel[:, :3, :3]).as_rotvec(), axis=1))
    assert turn.max() < 3.0
    side, forward = np.abs(rel[:, 1, 3]), np.abs(rel[:, 0, 3])
    assert np.all(side <= 0.1 * forward + 0.005)

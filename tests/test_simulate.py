"""The simulation presets: counts, determinism, the hard preset's confusions and false positives, the
aliasing office, the tiles preset."""

from __future__ import annotations

import numpy as np
import pandas as pd

from npslam_cli.config import SimulateConfig
from npslam_cli.sources.scenes import loop_length
from npslam_cli.sources.simulate import simulate


def test_paper_counts(paper_log):
    """15 objects, 5 classes x 3, several hundred poses 0.1 m apart, about a thousand detections."""
    log = paper_log
    assert len(log.gt_objects) == 15
    assert log.gt_objects["label"].value_counts().tolist() == [3] * 5
    assert 500 <= len(log.odometry) <= 1000
    steps = np.linalg.norm(np.diff(log.gt_poses[["x", "y"]].to_numpy(), axis=0), axis=1)
    assert abs(np.median(steps) - 0.1) < 0.01
    assert 800 <= len(log.measurements) <= 1300
    assert (log.measurements["gt_object"] >= 0).all()
    # every true object is seen, and from several passes
    assert log.measurements["gt_object"].nunique() == 15


def test_measurements_within_sensor_limits(paper_log):
    """Detections lie (up to noise) within the range and the field of view."""
    m = paper_log.measurements
    r = np.hypot(m["x"], m["y"])
    assert r.max() < 4.5 + 0.5
    far = r > 1.5  # close up, 0.1 m of noise moves the bearing a lot
    assert np.degrees(np.abs(np.arctan2(m["y"][far], m["x"][far]))).max() < 35 + 10


def test_deterministic_for_a_seed():
    """Same seed, same log; another seed, another log."""
    a, b = simulate(SimulateConfig(seed=5, n_poses=200)), simulate(SimulateConfig(seed=5, n_poses=200))
    c = simulate(SimulateConfig(seed=6, n_poses=200))
    pd.testing.assert_frame_equal(a.measurements, b.measurements)
    pd.testing.assert_frame_equal(a.odometry, b.odometry)
    assert not a.gt_objects[["x", "y"]].equals(c.gt_objects[["x", "y"]])


def test_odometry_drifts(paper_log):
    """Dead reckoning drifts away from the truth (otherwise there is nothing to correct)."""
    e = np.linalg.norm(paper_log.odometry[["x", "y"]].to_numpy() - paper_log.gt_poses[["x", "y"]].to_numpy(), axis=1)
    assert e[0] < 1e-9 and e.max() > 0.3


def test_hard_preset_has_false_positives_and_confusions():
    """The hard preset adds low-score false positives and wrong labels."""
    log = simulate(SimulateConfig(seed=0, preset="hard"))
    m = log.measurements
    fp = m[m["gt_object"] < 0]
    assert len(fp) > 20 and fp["score"].max() <= 0.4
    truth = log.gt_objects.set_index("object")["label"]
    real = m[m["gt_object"] >= 0]
    wrong = (real["label"].to_numpy() != truth.loc[real["gt_object"]].to_numpy()).mean()
    assert 0.05 < wrong < 0.3


def _dead_reckoning_ate(log) -> float:
    """Unaligned RMS position error of the odometry against the true poses."""
    d = log.odometry[["x", "y"]].to_numpy() - log.gt_poses[["x", "y"]].to_numpy()
    return float(np.sqrt((d**2).sum(axis=1).mean()))


def test_paper_and_hard_presets_ignore_the_new_fields():
    """The new fields and preset defaults leave the paper and hard presets as they were."""
    assert SimulateConfig().model_dump() == SimulateConfig(preset="paper").model_dump()
    assert SimulateConfig(preset="hard").n_poses == 850 and SimulateConfig(preset="hard").p_detect == 0.95


def test_aliasing_layout_and_drift():
    """17 objects: 10 chairs and 4 screens 1.2 m apart, 3 singles; odometry drifts past the spacing."""
    logs = [simulate(SimulateConfig(seed=s, preset="aliasing")) for s in (0, 1)]
    objects = logs[0].gt_objects
    assert len(objects) == 17
    counts = objects["label"].value_counts()
    assert counts["chair"] == 10 and counts["screen"] == 4
    assert all(counts[c] == 1 for c in ("plant", "lamp", "bag"))
    assert logs[0].dataset["classes"] == ["chair", "screen", "plant", "lamp", "bag"]
    for label in ("chair", "screen"):
        xy = objects.loc[objects["label"] == label, ["x", "y"]].to_numpy()
        d = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy)) * 1e9
        assert np.allclose(d.min(axis=1), 1.2, atol=0.25)
    for log in logs:
        assert _dead_reckoning_ate(log) > 1.0
        steps = np.linalg.norm(np.diff(log.gt_poses[["x", "y"]].to_numpy(), axis=0), axis=1)
        assert np.allclose(steps, 0.1, atol=1e-3)
        # three laps of a closed loop: the true path comes back to its start
        g = log.gt_poses[["x", "y"]].to_numpy()
        assert np.linalg.norm(g[-1] - g[0]) < 0.2
        assert log.dataset["noise"] == {"odom_sigma_xy": 0.015, "odom_sigma_theta": 0.0075, "meas_sigma": 0.1}


def test_aliasing_detections():
    """Every object is seen on every lap; ~10% confused labels; low-score clutter without an object."""
    log = simulate(SimulateConfig(seed=0, preset="aliasing"))
    m = log.measurements
    assert abs(len(log.odometry) * 0.1 - 3 * loop_length()) < 0.1  # three laps by default
    lap = (m["frame"] * 0.1 // loop_length()).astype(int)
    real = m[m["gt_object"] >= 0]
    assert (real.groupby(lap[real.index])["gt_object"].nunique() == 17).all()
    fp = m[m["gt_object"] < 0]
    assert 40 < len(fp) < 200 and fp["score"].max() < 0.4
    truth = log.gt_objects.set_index("object")["label"]
    wrong = real["label"].to_numpy() != truth.loc[real["gt_object"]].to_numpy()
    assert 0.05 < wrong.mean() < 0.15
    assert real["score"][wrong].max() <= 0.8


def test_aliasing_deterministic_and_overridable():
    """Same seed, same log; a field the user sets wins over the preset's default."""
    a = simulate(SimulateConfig(seed=4, preset="aliasing"))
    b = simulate(SimulateConfig(seed=4, preset="aliasing"))
    pd.testing.assert_frame_equal(a.measurements, b.measurements)
    pd.testing.assert_frame_equal(a.odometry, b.odometry)
    cfg = SimulateConfig(preset="aliasing", n_poses=200, p_detect=1.0)
    assert (cfg.n_poses, cfg.p_detect, cfg.p_confuse) == (200, 1.0, 0.1)
    assert len(simulate(cfg).odometry) == 200


def test_tiles():
    """K tiles: 15 K objects with unique ids, about K times the poses, one smooth path; deterministic."""
    one, two = simulate(SimulateConfig(seed=0, preset="tiles")), simulate(SimulateConfig(seed=0, preset="tiles", tiles=2))
    assert len(one.gt_objects) == 15 and len(two.gt_objects) == 30
    assert two.gt_objects["object"].is_unique and set(two.measurements["gt_object"]) == set(range(30))
    assert 1.9 < len(two.odometry) / len(one.odometry) < 2.3
    assert 500 <= len(one.odometry) <= 900 and 600 <= len(one.measurements) <= 1300
    assert two.gt_objects["x"].max() > 12.0  # the second tile is beside the first
    steps = np.linalg.norm(np.diff(two.gt_poses[["x", "y"]].to_numpy(), axis=0), axis=1)
    assert np.allclose(steps, 0.1, atol=1e-3)
    again = simulate(SimulateConfig(seed=0, preset="tiles", tiles=2))
    pd.testing.assert_frame_equal(two.measurements, again.measurements)
    pd.testing.assert_frame_equal(two.odometry, again.odometry)
    # tile 0 does not depend on how many tiles follow
    pd.testing.assert_frame_equal(one.gt_objects, two.gt_objects.iloc[:15])

"""The paper's simulation: counts, determinism, the hard preset's confusions and false positives."""

from __future__ import annotations

import numpy as np
import pandas as pd

from npslam_cli.config import SimulateConfig
from npslam_cli.simulate import simulate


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

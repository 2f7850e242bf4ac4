"""The nonparametric pose graph against its baselines on the paper's simulation (a few seeds)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.core.geometry import to_matrices, world_to_sensor
from npslam_cli.core.optimize import optimize
from npslam_cli.errors import MethodError
from npslam_cli.io.artifacts import MeasurementLog
from npslam_cli.reporting.metrics import object_errors, trajectory_errors
from npslam_cli.sources.simulate import simulate


def _run(log: MeasurementLog, method: str, **kw):
    return optimize(log, log.odometry, OptimizeConfig(method=method, **kw))


@pytest.fixture(scope="module", params=[0, 1])
def seeded(request):
    log = simulate(SimulateConfig(seed=request.param))
    return log, {m: _run(log, m) for m in ("ol", "r-slam", "np-graph", "oracle")}


def test_np_graph_finds_the_15_objects(seeded):
    """Exactly 15 objects, each true object matched within 0.5 m, in at most 6 iterations."""
    log, res = seeded
    r = res["np-graph"]
    assert len(r.objects) == 15
    assert int(r.iterations["iteration"].max()) <= 6
    err = object_errors(r.objects, log.gt_objects, 0.5, planar=True)
    assert err["matched"] == 15 and err["class_accuracy"] == 1.0
    counts = r.iterations["n_objects"].tolist()
    assert counts[0] == len(log.measurements) and counts[-1] == 15


def test_pose_error_ordering(seeded):
    """ATE: np-graph < r-slam < ol; r-slam keeps one object per class; ol one per detection."""
    log, res = seeded
    ate = {m: trajectory_errors(r.poses, log.gt_poses)["ate_rmse"] for m, r in res.items()}
    assert ate["np-graph"] < ate["r-slam"] < ate["ol"]
    assert len(res["r-slam"].objects) <= 5
    assert len(res["ol"].objects) == len(log.measurements)


def test_np_graph_close_to_oracle(seeded):
    """Pose errors within 10 % of the true association's, object errors within 15 %: the oracle is told the noise
    the simulation drew, np-graph estimates it (seed 1's loops read the odometry at 1.22x / 1.04x the drawn, and its
    objects come out 1.12x the oracle's)."""
    log, res = seeded
    ate = {m: trajectory_errors(res[m].poses, log.gt_poses)["ate_rmse"] for m in ("np-graph", "oracle")}
    obj = {m: object_errors(res[m].objects, log.gt_objects, 0.5, True)["mean_matched_distance"]
           for m in ("np-graph", "oracle")}
    assert ate["np-graph"] <= 1.1 * ate["oracle"]
    assert obj["np-graph"] <= 1.15 * obj["oracle"]


@pytest.mark.parametrize("seed", [1, 3])
def test_hard_preset(seed):
    """Confused labels and low-score false positives: the object count within 1 of the truth, the
    false detections left out through the label-0 posterior, the true ones kept."""
    log = simulate(SimulateConfig(seed=seed, preset="hard"))
    r = _run(log, "np-graph")
    assert abs(len(r.objects) - 15) <= 1
    m = log.measurements.merge(r.associations, on="det")
    assert (m.loc[m["gt_object"] < 0, "object"] < 0).mean() > 0.9
    assert (m.loc[m["gt_object"] >= 0, "object"] >= 0).mean() > 0.97


def test_low_score_object_is_removed(paper_log):
    """An object made only of low-score detections is removed by the label-0 posterior."""
    log = paper_log
    ghost = np.array([5.0, 5.0, 0.0])
    T = to_matrices(log.gt_poses[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy())
    local = world_to_sensor(T, np.tile(ghost, (len(T), 1)))
    visible = np.flatnonzero((np.hypot(local[:, 0], local[:, 1]) < 4.0) & (local[:, 0] > 0)
                             & (np.abs(np.arctan2(local[:, 1], local[:, 0])) < 0.5))[::3][:25]
    assert len(visible) >= 10
    rng = np.random.default_rng(0)
    extra = pd.DataFrame({
        "det": np.arange(len(visible)) + len(log.measurements), "frame": visible.astype(np.int64),
        "stamp": log.odometry["stamp"].to_numpy()[visible], "label": "cup", "score": rng.uniform(0.05, 0.25, len(visible)),
        "x": local[visible, 0] + rng.normal(0, 0.05, len(visible)), "y": local[visible, 1] + rng.normal(0, 0.05, len(visible)),
        "z": 0.0, "gt_object": -1})
    log2 = MeasurementLog(pd.concat([log.measurements, extra], ignore_index=True), log.odometry, log.dataset,
                          log.gt_poses, log.gt_objects)
    r = _run(log2, "np-graph")
    assert len(r.objects) == 15
    ghost_assoc = r.associations[r.associations["det"].isin(extra["det"])]
    assert (ghost_assoc["object"] == -1).mean() > 0.8
    d = np.hypot(r.objects["x"] - ghost[0], r.objects["y"] - ghost[1])
    assert (r.objects.loc[d < 0.5, "label"] != "cup").all()


def test_nn_baseline_runs(paper_log):
    """Greedy nearest neighbour: more objects than the truth (drift splits them), fewer than detections."""
    r = _run(paper_log, "nn")
    assert 15 <= len(r.objects) < len(paper_log.measurements) / 5


def test_oracle_needs_ground_truth(small_log):
    """The oracle refuses a log without gt_object, with a clear message."""
    m = small_log.measurements.drop(columns=["gt_object"])
    log = MeasurementLog(m, small_log.odometry, small_log.dataset)
    with pytest.raises(MethodError, match="gt_object"):
        _run(log, "oracle")


def test_deterministic(small_log):
    """Same input and config, same result."""
    a, b = _run(small_log, "np-graph"), _run(small_log, "np-graph")
    pd.testing.assert_frame_equal(a.objects, b.objects)
    pd.testing.assert_frame_equal(a.poses, b.poses)


def test_stata_office_3d(shared_data):
    """The authors' Stata log loads and np-graph runs in 3D: fewer objects than r-slam's spread suggests."""
    from npslam_cli.sources.datasets import load_dataset

    log = load_dataset(shared_data / "mu2016_stata_objects")
    assert len(log.odometry) == 696 and len(log.measurements) == 1591 and not log.planar
    cfg = dict(max_iters=3)
    np_ = _run(log, "np-graph", **cfg)
    rs = _run(log, "r-slam")
    assert len(rs.objects) == len(log.dataset["classes"])
    assert 15 < len(np_.objects) < 200
    var_np = np_.objects.loc[np_.objects["n_measurements"] > 1, "var"].mean()
    var_rs = rs.objects["var"].mean()
    assert var_np < 0.1 * var_rs

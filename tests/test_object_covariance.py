"""The marginal covariance of every object's position (objects.parquet `cov_*`): equal to gtsam.Marginals of
the graph each method solved, symmetric positive semi-definite, shrinking with more measurements."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pandas as pd
import pytest
from helpers import fabricate_log, out_and_back
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.geometry import POSE_COLUMNS, to_matrices, world_to_sensor
from npslam_cli.core.graph import L, PoseGraph, X
from npslam_cli.core.optimize import METHODS, prepare, run_ol
from npslam_cli.core.optimize.baselines import run_oracle
from npslam_cli.core.optimize.problem import chain_pose_covariances, object_covariances
from npslam_cli.core.optimize.tables import COV_COLUMNS
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog, read_map, write_map
from npslam_cli.io.checks import check_log

OBJECTS_2D = np.array([[1.0, 1.0], [2.5, -1.0], [4.1, 0.7]])


def cov_matrices_of(objects: pd.DataFrame) -> np.ndarray:
    """(K, 3, 3) from the cov_* columns."""
    c = objects[list(COV_COLUMNS)].to_numpy(dtype=float)
    return np.stack([[[a, b, e], [b, d, f], [e, f, g]] for a, b, e, d, f, g in c]) if len(c) else np.zeros((0, 3, 3))


def log_3d(n: int = 40) -> MeasurementLog:
    """A non-planar log: poses rolling, pitching and climbing along x, four objects at different heights, each
    seen from every pose within 3 m, noise-free."""
    t = np.arange(n)
    rot = Rotation.from_euler("xyz", np.column_stack([0.1 * np.cos(0.2 * t), 0.08 * np.sin(0.3 * t), 0.03 * t]))
    poses = pd.DataFrame(np.column_stack([0.1 * t, 0.3 * np.sin(0.1 * t), 0.05 * t, rot.as_quat()]), columns=POSE_COLUMNS)
    poses.insert(0, "stamp", t * 0.1)
    poses.insert(0, "frame", t.astype(np.int64))
    objects = np.array([[1.0, 1.0, 0.5], [2.5, -1.0, 1.5], [3.5, 1.2, 2.0], [0.5, -0.8, 0.0]])
    T = to_matrices(poses[POSE_COLUMNS].to_numpy())
    rows = []
    for f in range(n):
        near = np.flatnonzero(np.linalg.norm(objects - T[f, :3, 3], axis=1) <= 3.0)
        off = world_to_sensor(np.repeat(T[f][None], len(near), axis=0), objects[near])
        rows += [{"frame": f, "stamp": f * 0.1, "label": "box", "score": 0.9, "x": o[0], "y": o[1], "z": o[2], "gt_object": int(k)}
                 for k, o in zip(near, off, strict=True)]
    meas = pd.DataFrame(rows)
    meas.insert(0, "det", np.arange(len(meas), dtype=np.int64))
    gt = pd.DataFrame({"object": np.arange(4, dtype=np.int64), "label": "box", "x": objects[:, 0], "y": objects[:, 1],
                       "z": objects[:, 2]})
    dataset = {"planar": False, "classes": ["box"], "noise": {"odom_sigma_xy": 0.02, "odom_sigma_theta": 0.01, "meas_sigma": 0.1}}
    return check_log(MeasurementLog(meas, poses, dataset, poses.copy(), gt), Path("fabricated-3d"))


def planar_log() -> MeasurementLog:
    return fabricate_log(out_and_back(25, step=0.2, gap=2.0), OBJECTS_2D, ["chair", "chair", "desk"], max_range=2.5)


@pytest.mark.parametrize("make", [planar_log, log_3d], ids=["planar", "3d"])
def test_fbf_covariances_equal_gtsam_marginals_of_the_whole_graph(make):
    """fbf-init / ol (every detection its own object, a leaf): the cov_* columns equal gtsam.Marginals of the
    whole graph, objects included (the leaf propagation and the odometry-chain shortcut are exact)."""
    log = make()
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    res = run_ol(p, p.odometry, cfg)
    g = PoseGraph(p.planar)
    for t, row in enumerate(p.odometry):
        g.add_pose(t, row)
    g.add_prior(0, p.odometry[0], p.prior_sigma)
    for t in range(1, len(p.odometry)):
        g.add_odometry(t - 1, t, p.odometry[t - 1], p.odometry[t], p.sigma_xy, p.sigma_theta)
    xyz = res.objects[["x", "y", "z"]].to_numpy()
    for i in range(len(p.det)):
        g.add_object(i, xyz[i])
        g.add_measurement(int(p.frame_index[i]), i, p.offset[i], p.cov[i])
    m = gtsam.Marginals(g.graph, g.values)
    d = p.dim
    got = cov_matrices_of(res.objects)
    want = np.stack([m.marginalCovariance(L(i)) for i in range(len(p.det))])
    np.testing.assert_allclose(got[:, :d, :d], want, rtol=1e-6, atol=1e-12)
    assert np.all(got[:, d:, :] == 0) and np.all(got[:, :, d:] == 0)
    chain = chain_pose_covariances(p.odometry, p.planar, p.prior_sigma, p.sigma_xy, p.sigma_theta)
    np.testing.assert_allclose(chain, np.stack([m.marginalCovariance(X(t)) for t in range(len(p.odometry))]), rtol=1e-6,
                               atol=1e-14)


@pytest.mark.parametrize("method", ["r-slam", "nn", "mu2016", "np-graph", "oracle"])
def test_each_method_gives_the_marginals_of_the_graph_it_solved(small_log, monkeypatch, method):
    """The cov_* of each final object equal gtsam.Marginals of the last graph the method optimised (its noise:
    r-slam's robust kernel, mu2016's published constants), found by the object's solved position; every one is
    symmetric PSD and its z-terms are 0 on this planar log."""
    graphs: list[PoseGraph] = []
    optimize = PoseGraph.optimize

    def spy(self: PoseGraph, max_iterations: int = 100) -> float:
        graphs.append(self)
        return optimize(self, max_iterations)

    monkeypatch.setattr(PoseGraph, "optimize", spy)
    cfg = OptimizeConfig(method=method)
    p = prepare(small_log, cfg)
    res = METHODS[method](p, p.odometry, cfg, None)
    g = graphs[-1]
    m = gtsam.Marginals(g.graph, g.values)
    solved = g.objects()[:, :2]
    got = cov_matrices_of(res.objects)
    assert len(got) > 0
    for n, xy in enumerate(res.objects[["x", "y"]].to_numpy()):
        k = int(np.flatnonzero(np.all(solved == xy, axis=1))[0])
        np.testing.assert_allclose(got[n, :2, :2], m.marginalCovariance(L(g.object_ids[k])), rtol=1e-6, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(got[:, :2, :2]) > 0) and np.all(got[:, 2, :] == 0)
    assert res.iteration_objects is not None and not set(COV_COLUMNS) & set(res.iteration_objects.columns)


def test_3d_covariances_have_z_terms():
    """On a non-planar log the oracle's covariances are full 3x3 (z-terms non-zero), symmetric PD."""
    log = log_3d()
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    cov = cov_matrices_of(run_oracle(p, p.odometry, cfg).objects)
    assert np.all(cov[:, 2, 2] > 0) and np.any(np.abs(cov[:, 0, 2]) > 0)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def _loewner_ge(a: np.ndarray, b: np.ndarray) -> bool:
    """a >= b in the Loewner order (a - b PSD), to rounding."""
    return bool(np.linalg.eigvalsh(a - b).min() >= -1e-9 * max(np.abs(a).max(), 1e-12))


def test_covariance_shrinks_with_more_measurements():
    """The oracle on one scene twice, the second with every other detection of object 0 dropped: object 0's
    covariance grows (its trace by more than a tenth), and no object's shrinks (Loewner order)."""
    log = planar_log()
    m = log.measurements
    drop = (m["gt_object"] == 0) & (m["det"] % 2 == 1)
    fewer = MeasurementLog(m[~drop].reset_index(drop=True).assign(det=lambda d: np.arange(len(d), dtype=np.int64)),
                           log.odometry, log.dataset, log.gt_poses, log.gt_objects)
    cfg = OptimizeConfig()
    covs = []
    for lg in (log, fewer):
        p = prepare(lg, cfg)
        res = run_oracle(p, p.odometry, cfg)
        covs.append(cov_matrices_of(res.objects.sort_values("x"))[:, :2, :2])
    full, less = covs
    assert np.trace(less[0]) > 1.1 * np.trace(full[0])
    assert all(_loewner_ge(less[k], full[k]) for k in range(len(full)))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.booleans(), min_size=120, max_size=120))
def test_dropping_measurements_never_shrinks_a_covariance(mask):
    """Hypothesis: at a fixed linearisation point, leaving any measurements out of an object's graph (one
    always stays) gives every object a covariance at least as large (Loewner order)."""
    log = planar_log()
    p = prepare(log, OptimizeConfig())
    rows = p.gt_object.astype(np.int64)
    xyz = np.column_stack([OBJECTS_2D, np.zeros(len(OBJECTS_2D))])
    full = object_covariances(p, p.odometry, rows, xyz)
    keep = np.array(mask + [True] * max(0, len(rows) - len(mask)))[: len(rows)]
    for k in range(len(xyz)):  # the first measurement of each object stays
        keep[np.flatnonzero(rows == k)[0]] = True
    less = object_covariances(p, p.odometry, np.where(keep, rows, -1), xyz)
    assert all(_loewner_ge(less[k], full[k]) for k in range(len(xyz)))


def test_maps_without_covariance_columns_still_read(small_log, tmp_path):
    """objects.parquet from before the cov_* columns reads as it is; a negative variance is refused by the
    schema, naming the row and column."""
    cfg = OptimizeConfig()
    p = prepare(small_log, cfg)
    res = run_ol(p, p.odometry, cfg)
    write_map(res, tmp_path / "map")
    path = tmp_path / "map" / "objects.parquet"
    objs = pd.read_parquet(path)
    objs.drop(columns=list(COV_COLUMNS)).to_parquet(path)
    assert not set(COV_COLUMNS) & set(read_map(tmp_path / "map").objects.columns)
    objs.assign(cov_yy=lambda d: np.where(d["object"] == 3, -1.0, d["cov_yy"])).to_parquet(path)
    with pytest.raises(InputError, match="row 3, column cov_yy"):
        read_map(tmp_path / "map")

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

import npslam_cli.core.optimize.mu2016 as mu2016
import npslam_cli.core.optimize.tables as tables_module
from npslam_cli.config import OptimizeConfig
from npslam_cli.core.geometry import POSE_COLUMNS, to_matrices, world_to_sensor
from npslam_cli.core.graph import L, PoseGraph, X
from npslam_cli.core.optimize import METHODS, prepare, run_ol
from npslam_cli.core.optimize.baselines import run_oracle
from npslam_cli.core.optimize.covariances import (
    chain_object_covariances,
    chain_pose_covariances,
    object_covariances,
    solved_object_covariances,
)
from npslam_cli.core.optimize.problem import GraphNoise, solve
from npslam_cli.core.optimize.tables import COV_COLUMNS, final_covariances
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


SOLVING = [("r-slam", {}), ("nn", {}), ("mu2016", {}), ("mu2016", {"mu2016_fp_thre": 1}), ("np-graph", {}), ("oracle", {})]
SOLVING_IDS = ["r-slam", "nn", "mu2016", "mu2016-fp_thre1", "np-graph", "oracle"]


@pytest.mark.parametrize(("method", "settings"), SOLVING, ids=SOLVING_IDS)
def test_each_method_gives_the_marginals_of_the_graph_it_solved(small_log, monkeypatch, method, settings):
    """The cov_* of each final object equal gtsam.Marginals of the last graph the method optimised (its noise:
    r-slam's robust kernel, mu2016's published constants; with mu2016_fp_thre 1 one object is left out of it
    and of the map), found by the object's solved position; every one is symmetric PSD and its z-terms are 0
    on this planar log."""
    graphs: list[PoseGraph] = []
    optimize = PoseGraph.optimize

    def spy(self: PoseGraph, max_iterations: int = 100) -> float:
        graphs.append(self)
        return optimize(self, max_iterations)

    monkeypatch.setattr(PoseGraph, "optimize", spy)
    cfg = OptimizeConfig(method=method, **settings)
    p = prepare(small_log, cfg)
    res = METHODS[method](p, p.odometry, cfg, None)
    # the last graph that holds the map's objects (the oracle solves two and keeps the better)
    xy = res.objects[["x", "y"]].to_numpy()
    g = next(g for g in reversed(graphs) if len(g.object_ids) == len(res.objects)
             and all(np.all(g.objects()[:, :2] == v, axis=1).any() for v in xy))
    m = gtsam.Marginals(g.graph, g.values)
    solved = g.objects()[:, :2]
    got = cov_matrices_of(res.objects)
    assert len(got) > 0
    for n, xy in enumerate(res.objects[["x", "y"]].to_numpy()):
        k = int(np.flatnonzero(np.all(solved == xy, axis=1))[0])
        np.testing.assert_allclose(got[n, :2, :2], m.marginalCovariance(L(g.object_ids[k])), rtol=1e-6, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(got[:, :2, :2]) > 0) and np.all(got[:, 2, :] == 0)
    assert res.iteration_objects is not None and not set(COV_COLUMNS) & set(res.iteration_objects.columns)


@pytest.mark.parametrize(("method", "settings"), SOLVING, ids=SOLVING_IDS)
def test_the_rebuilt_graph_gives_what_the_solved_graph_gives(small_log, monkeypatch, method, settings):
    """final_covariances' two paths agree: the graph rebuilt for the final association at the final estimate
    with the noise of the method's solve (r-slam's robust kernel, mu2016's constants) gives what the last
    solve's own Marginals gave (the path every solving method takes here, np-graph included: its final map is
    solved after its last prune). For r-slam a Gaussian rebuild would not: the kernel matters."""
    seen: list[tuple] = []
    cached = tables_module.solved_object_covariances

    def spy(p, poses, rows, n_objects, noise=GraphNoise()):
        out = cached(p, poses, rows, n_objects, noise)
        seen.append((poses, rows, noise, out))
        return out

    monkeypatch.setattr(tables_module, "solved_object_covariances", spy)
    cfg = OptimizeConfig(method=method, **settings)
    if method == "np-graph":  # its solve's noise is then the log's, which object_covariances rebuilds with
        cfg = cfg.model_copy(update={"noise": cfg.noise.model_copy(update={"estimate": False})})
    p = prepare(small_log, cfg)
    res = METHODS[method](p, p.odometry, cfg, None)
    poses, rows, noise, got = seen[-1]
    assert got is not None and len(got) == len(res.objects)
    assert noise == (GraphNoise(robust=cfg.robust_kernel, robust_k=cfg.robust_k) if method == "r-slam"
                     else mu2016.NOISE if method == "mu2016" else GraphNoise())
    xyz = res.objects[["x", "y", "z"]].to_numpy()
    np.testing.assert_allclose(object_covariances(p, poses, rows, xyz, noise), got, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(cov_matrices_of(res.objects)[:, :2, :2], got, rtol=1e-12, atol=1e-15)
    # the last solve's graph is not another noise's
    assert solved_object_covariances(p, poses, rows, len(xyz), GraphNoise(robust="cauchy", robust_k=0.5)) is None
    if method == "r-slam":
        assert not np.allclose(object_covariances(p, poses, rows, xyz), got, rtol=1e-2)


def test_mu2016_maps_only_the_objects_its_last_solve_held(small_log, monkeypatch):
    """mu2016 solves only the objects with more than mu2016_fp_thre detections (in_graph); one left out of its
    last solve is not in the map (its detections are outliers), so every object of the map has the marginal of
    that solve's graph, and the final covariances come from that graph."""
    calls: list[tuple[np.ndarray, np.ndarray]] = []
    batch_solve = mu2016.batch_solve

    def spy(p, poses, assign, objs, in_graph, max_iterations):
        calls.append((assign.copy(), np.asarray(in_graph).copy()))
        return batch_solve(p, poses, assign, objs, in_graph, max_iterations)

    monkeypatch.setattr(mu2016, "batch_solve", spy)
    cfg = OptimizeConfig(method="mu2016", mu2016_fp_thre=1)
    p = prepare(small_log, cfg)
    res = mu2016.run_mu2016(p, p.odometry, cfg)
    assign, in_graph = calls[-1]
    left_out = np.setdiff1d(np.unique(assign), in_graph)
    assert len(left_out) > 0  # this log has an object the solve left out
    final = res.associations["object"].to_numpy()
    assert np.array_equal(final >= 0, np.isin(assign, in_graph)) and len(res.objects) == len(in_graph)
    assert (res.objects["n_measurements"] > cfg.mu2016_fp_thre).all()
    assert p.last_solution is not None
    assert solved_object_covariances(p, p.last_solution.poses, final, len(res.objects), mu2016.NOISE) is not None


def test_objects_pruned_after_the_last_solve_leave_the_covariances_graph():
    """When an object leaves the map after the last solve (pruned as a false positive), that solve's graph is
    not the final association's: final_covariances takes gtsam.Marginals of the graph without the pruned
    object's factors, at the final estimate (built here by hand), which are larger than the solve's for the
    objects that stay."""
    log = planar_log()
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    gt = p.gt_object.astype(np.int64)
    sol = solve(p, p.odometry, gt, cfg)
    rows = np.where(gt == 2, -1, gt)  # object 2 (seen many times) pruned; objects 0 and 1 stay as rows 0 and 1
    xyz = np.stack([sol.locations[0], sol.locations[1]])
    assert solved_object_covariances(p, sol.poses, rows, 2) is None
    got = final_covariances(p, sol.poses, rows, xyz)[:, :2, :2]
    g = PoseGraph(True)
    for t, row in enumerate(sol.poses):
        g.add_pose(t, row)
    g.add_prior(0, p.odometry[0], p.prior_sigma)
    for t in range(1, len(sol.poses)):
        g.add_odometry(t - 1, t, p.odometry[t - 1], p.odometry[t], p.sigma_xy, p.sigma_theta)
    for k in (0, 1):
        g.add_object(k, xyz[k])
    for i in np.flatnonzero(rows >= 0):
        g.add_measurement(int(p.frame_index[i]), int(rows[i]), p.offset[i], p.cov[i])
    m = gtsam.Marginals(g.graph, g.values)
    np.testing.assert_allclose(got, np.stack([m.marginalCovariance(L(k)) for k in (0, 1)]), rtol=1e-6, atol=1e-12)
    _, before = sol.graph.marginal_covariances([], [0, 1])
    assert all(_loewner_ge(got[k], before[k]) for k in (0, 1))
    assert np.trace(got[1]) > 1.003 * np.trace(before[1])  # 0.6% here: the cached marginals are not these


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


def test_an_indeterminate_final_graph_falls_back_to_the_odometry_chain(small_log, monkeypatch):
    """Where gtsam cannot factor the final graph (mu2016 on the hard preset, seed 7, puts an object at range
    1.5e-5 m of pose 532), the method still ends: its covariances are the odometry chain's, fused per object,
    which for one-measurement objects (fbf-init) is exactly the leaf propagation."""
    from npslam_cli.config import SimulateConfig
    from npslam_cli.sources.simulate import simulate

    cfg = OptimizeConfig()
    p = prepare(small_log, cfg)
    res = run_ol(p, p.odometry, cfg)
    rows = res.associations["object"].to_numpy()
    np.testing.assert_allclose(chain_object_covariances(p, p.odometry, rows, len(res.objects)),
                               cov_matrices_of(res.objects)[:, :2, :2], rtol=1e-9)
    log = simulate(SimulateConfig(preset="hard", seed=7))
    out = METHODS["mu2016"](prepare(log, cfg), prepare(log, cfg).odometry, cfg.model_copy(update={"method": "mu2016"}))
    cov = cov_matrices_of(out.objects)[:, :2, :2]
    assert len(out.objects) and np.all(np.linalg.eigvalsh(cov) > 0)

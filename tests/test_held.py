"""No run dies for one object: a variable gtsam finds indeterminate is held with a weak prior where it happens
(batch LM, Marginals, an ISAM2 update, ISAM2's marginals), the run goes on, and the hold is named and counted."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.core.graph import HOLD_SIGMA, MAX_HOLDS, IncrementalGraph, L, PoseGraph, collect_held
from npslam_cli.io.artifacts import read_map

ORIGIN = np.array([0.0, 0, 0, 0, 0, 0, 1])


def _at(x: float) -> np.ndarray:
    return np.array([x, 0, 0, 0, 0, 0, 1.0])


def _chain(g: PoseGraph, n: int, start: int = 0) -> None:
    """Poses start..n-1 along x, odometry between them, and object 1 seen from each (well determined)."""
    if start == 0:
        g.add_pose(0, ORIGIN)
        g.add_prior(0, ORIGIN, 1e-3)
        g.add_object(1, np.array([2.0, 2.0, 0.0]))
        g.add_measurement(0, 1, np.array([2.0, 2.0, 0.0]), np.eye(3) * 0.01)
        start = 1
    for t in range(start, n):
        g.add_pose(t, _at(t))
        g.add_odometry(t - 1, t, _at(t - 1), _at(t), 0.1, 0.1)
        g.add_measurement(t, 1, np.array([2.0 - t, 2.0, 0.0]), np.eye(3) * 0.01)


def _undetermined(g: PoseGraph, k: int) -> None:
    """Object k with information along x only: gtsam cannot eliminate it."""
    g.add_object(k, np.array([1.0, 1.0, 0.0]))
    g.graph.add(gtsam.PriorFactorPoint2(L(k), gtsam.Point2(1.0, 1.0), gtsam.noiseModel.Diagonal.Precisions(np.array([100.0, 0.0]))))


def test_isam2_update_holds_the_object_and_goes_on():
    """The update that brings an undetermined object in holds it (the Bayes tree refactored with its weak prior):
    its undetermined axis has the prior's variance, the rest of the graph is as without it, and later updates run."""
    g, ref = IncrementalGraph(True), IncrementalGraph(True)
    for x in (g, ref):
        _chain(x, 5)
        x.update()
    g.rows_of = lambda k: np.array([7, 8])
    _undetermined(g, 437)
    with collect_held() as held:
        new = g.update()
    # first QR instead of Cholesky (what a poorly conditioned long chain needs), then, as the object is undetermined
    # whatever the factorization, the weak prior
    assert [(h.kind, h.index, h.where, h.remedy) for h in new] == [("l", 437, "ISAM2 update", "QR"),
                                                                   ("l", 437, "ISAM2 update", "weak prior")]
    assert held == new and held[0].rows.tolist() == [7, 8]
    np.testing.assert_allclose(g.marginal("l", 437), np.diag([0.01, HOLD_SIGMA**2]), rtol=1e-3)
    np.testing.assert_allclose(g.object_position(1), ref.object_position(1), atol=1e-9)
    for x in (g, ref):
        _chain(x, 8, start=5)
        x.update()
    np.testing.assert_allclose(g.pose_matrix(7), ref.pose_matrix(7), atol=1e-9)
    assert g.joint_covariance([7], [1, 437]).shape == (7, 7)


def test_batch_marginals_hold_the_object_and_keep_the_others():
    """Marginals of a solved graph with one undetermined object: the others' are those of the graph without it."""
    g, ref = PoseGraph(True), PoseGraph(True)
    for x in (g, ref):
        _chain(x, 5)
    _undetermined(g, 437)
    with collect_held() as held:
        g.optimize()
        _, cov = g.marginal_covariances([], [1, 437])
    ref.optimize()
    _, cov_ref = ref.marginal_covariances([], [1])
    assert [(h.kind, h.index, h.where) for h in held] == [("l", 437, "marginals")]
    np.testing.assert_allclose(cov[1], cov_ref[1], rtol=1e-9)
    assert cov[437][1, 1] == pytest.approx(HOLD_SIGMA**2, rel=1e-3)


def test_a_graph_broken_as_a_whole_still_fails():
    """More than MAX_HOLDS undetermined variables: the first of gtsam's errors is raised (the CLI explains it)."""
    g = PoseGraph(True)
    _chain(g, 3)
    for k in range(100, 101 + MAX_HOLDS):
        _undetermined(g, k)
    with pytest.raises(RuntimeError, match=r"Symbol: l\d+"):
        g.marginal_covariances([], [1])
    assert len(g.held) == MAX_HOLDS


def test_an_object_at_the_sensor_ends_with_a_map_and_warnings_naming_the_variables(small_log, tmp_path):
    """One object's detections all at the sensor's origin (range 0, which the stages' input check refuses; here in
    memory, sound covariances): gtsam cannot eliminate near it; the oracle ends with a map, one warning per hold
    naming the variable, and notes (solver_notes.json) counting them per place and remedy."""
    from npslam_cli.config import OptimizeConfig
    from npslam_cli.core.optimize import optimize
    from npslam_cli.errors import SolverWarning
    from npslam_cli.io.artifacts import write_map

    m = small_log.measurements.copy()
    m.loc[m["gt_object"] == int(m["gt_object"].value_counts().index[0]), ["x", "y"]] = 0.0
    log = type(small_log)(m, small_log.odometry, small_log.dataset, small_log.gt_poses, small_log.gt_objects)
    with pytest.warns(SolverWarning) as record:
        res = optimize(log, log.odometry, OptimizeConfig(method="oracle"))
    notes = res.notes
    assert notes is not None and len(record) == len(notes["held"]) >= 1
    assert all(n["variable"] in str(w.message) and "the run went on" in str(w.message)
               for n, w in zip(notes["held"], record, strict=True))
    assert sum(notes["held_counts"].values()) == len(notes["held"]) and len(res.objects) > 1
    write_map(res, tmp_path)
    assert read_map(tmp_path).notes == notes


def test_tables_only(stages):
    """--no-viewer: fbf-init and optimize write their tables and no map.mcap."""
    fbf, opt = stages / "fbf2", stages / "opt"
    assert CliRunner().invoke(app, ["fbf-init", str(stages / "sim"), str(fbf), "--no-viewer"]).exit_code == 0
    r = CliRunner().invoke(app, ["optimize", str(fbf), str(opt), "--method", "ol", "--no-viewer"])
    assert r.exit_code == 0, r.stderr
    for d in (fbf, opt):
        assert (d / "objects.parquet").exists() and not (d / "map.mcap").exists()



def test_isam2_does_not_run_away_on_a_log_noisier_than_stated():
    """The tiles preset (K = 10, seed 0) drawn at 1.5 times its stated noise, the detections one frame late: with
    Gauss-Newton steps ISAM2's estimate ran away during np-graph's incremental association (poses 100 m out by
    frame 3,000, 10^9 m at its end, in a world 50 m across), and the batch marginals after it found pose x5669
    indeterminate: the run died (before np-graph looked for a clock error, which now undoes the offset). The steps
    were taken at a linearization point gtsam refreshed only every 10th update; relinearizing at every one, the
    association's poses stay in the world (dog-leg steps kept them there too, in 1.6 times the time)."""
    from npslam_cli.config import OptimizeConfig, SimulateConfig
    from npslam_cli.core.class_model import dirichlet_prior, label_evidence
    from npslam_cli.core.geometry import POSE_COLUMNS
    from npslam_cli.core.optimize import prepare
    from npslam_cli.core.optimize.incremental import associate_incremental
    from npslam_cli.core.optimize.noise import estimate_noise
    from npslam_cli.core.optimize.problem import base_log_density
    from npslam_cli.sources.simulate import simulate

    log = simulate(SimulateConfig(preset="tiles", seed=0, tiles=10, meas_noise_scale=1.5, odom_noise_scale=1.5,
                                  detection_offset=1))
    cfg = OptimizeConfig(method="np-graph", noise={"max_frame_offset": 0})  # the offset kept, as when it ran away
    p = prepare(log, cfg)
    poses = log.odometry.sort_values("frame")[POSE_COLUMNS].to_numpy(dtype=float)
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    log_p0 = base_log_density(p.world(poses)[0], cfg.base_margin)
    p, _, tr = estimate_noise(p, poses, ev, alpha, cfg, log_p0)
    inc = associate_incremental(p, poses, tr, ev, alpha, cfg, log_p0, None)
    extent = float(log.gt_poses[["x", "y"]].abs().max().max())
    assert float(np.abs(inc.poses[:, :2]).max()) < 2 * extent

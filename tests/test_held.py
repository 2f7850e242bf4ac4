"""No run dies for one object: a variable gtsam finds indeterminate is held with a weak prior where it happens
(batch LM, Marginals, an ISAM2 update, ISAM2's marginals), the run goes on, and the hold is named and counted."""

from __future__ import annotations

import gtsam
import numpy as np
import pandas as pd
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


def test_np_graph_ends_with_a_map_and_a_warning_naming_the_object(stages):
    """One object's measurements with near-singular covariances (conditioned 1e12, as a broken detector's): np-graph
    ends, writes the map, warns on one line naming the object, and solver_notes.json counts the holds per place."""
    sim = stages / "sim"
    m = pd.read_parquet(sim / "measurements.parquet")
    target = int(m["gt_object"].value_counts().index[0])
    bad = np.diag([1e-9, 1e3, 1.0]).ravel().tolist()
    good = np.diag([0.01, 0.01, 1.0]).ravel().tolist()
    m["cov"] = [bad if g == target else good for g in m["gt_object"]]
    m.to_parquet(sim / "measurements.parquet")
    fbf = stages / "fbf2"
    assert CliRunner().invoke(app, ["fbf-init", str(sim), str(fbf), "--no-viewer"]).exit_code == 0
    assert not (fbf / "map.mcap").exists()
    r = CliRunner().invoke(app, ["optimize", str(fbf), str(stages / "opt"), "--method", "np-graph", "--no-viewer"])
    assert r.exit_code == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("npslam: warning: np-graph: gtsam found object l")]
    assert lines and all("held with a weak prior" in ln for ln in lines)
    res = read_map(stages / "opt")
    assert res.notes is not None and sum(res.notes["held_counts"].values()) == len(res.notes["held"]) >= 1
    assert not (stages / "opt" / "map.mcap").exists() and len(res.objects) > 1

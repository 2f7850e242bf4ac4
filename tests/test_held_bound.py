"""The held bound on a pairing's relative covariance (`candidates.held_bound`, issue 21): it is above the
exact joint marginal it stands in for, the odometry part bounds a real chain's, and cutting candidates with
it changes no decision while it asks the Bayes tree for fewer objects."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.core.graph.incremental import IncrementalGraph
from npslam_cli.core.optimize import candidates, optimize
from npslam_cli.core.optimize.scores import Drift
from npslam_cli.sources.simulate import simulate


@pytest.mark.parametrize(("a", "b", "o", "sxy", "sth", "step"), [
    (0, 80, (1.5, -0.8), 0.03, 0.02, 0.2), (30, 80, (1.5, -0.8), 0.03, 0.02, 0.2), (80, 20, (1.5, -0.8), 0.03, 0.02, 0.2),
    (50, 51, (1.5, -0.8), 0.03, 0.02, 0.2), (51, 50, (0.0, 0.0), 0.03, 0.02, 0.2), (52, 50, (0.0, 0.0), 1e-3, 0.05, 1.0),
    (51, 50, (0.0, 0.0), 1e-3, 0.05, 1.0), (50, 52, (0.0, 0.0), 1e-3, 0.05, 1.0)])
def test_point_variance_bounds_a_chain(a, b, o, sxy, sth, step):
    """For a point rigidly attached to frame b of a curved odometry chain, gtsam's marginal of the point with
    frame a held fixed stays below `Drift.point_variance(a, b, |o|^2)`, and within 12x of it; forward and backward
    chains, short ones where the heading's pivot matters most."""
    n = 81
    th = np.cumsum(np.full(n, 0.04))
    xy = np.cumsum(np.column_stack([step * np.cos(th), step * np.sin(th)]), axis=0)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    poses = [gtsam.Pose2(x, y, t) for (x, y), t in zip(xy, th, strict=True)]
    for i, p in enumerate(poses):
        values.insert(i, p)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sxy, sxy, sth]))
    for i in range(n - 1):
        graph.add(gtsam.BetweenFactorPose2(i, i + 1, poses[i].between(poses[i + 1]), noise))
    graph.add(gtsam.PriorFactorPose2(a, poses[a], gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    P = gtsam.Marginals(graph, values).marginalCovariance(b)
    o = np.array(o)  # the point in frame b
    R = poses[b].rotation().matrix()
    J = np.column_stack([R, R @ np.array([-o[1], o[0]])])
    exact = float(np.linalg.eigvalsh(J @ P @ J.T)[-1])
    bound = float(Drift(xy, sxy, sth).point_variance(np.array([a]), b, float(o @ o))[0])
    assert exact <= bound <= 12.0 * exact, (exact, bound)


def _run(log, monkeypatch, cut: bool):
    """np-graph on `log`; with `cut` False the held bound is never below the others (no candidate is cut by it).
    Returns the result, the objects asked of the Bayes tree's joint marginals, and (exact / raw held bound) of
    every pairing whose object had a held marginal."""
    asked, ratios = [], []
    joint = IncrementalGraph.joint_covariance

    def counting(self, poses, objects):
        asked.append(len(objects))
        return joint(self, poses, objects)

    hold, held = candidates.hold, candidates.held_bound

    def checking(rp, looks, pairs, P, col_x, col_l):
        d, dp = rp.d, 3 if rp.p.planar else 6
        for n, c in pairs:
            lk, k = looks[n], looks[n].cand[c]
            if k not in col_l or rp.ix.rel_rf[k] < 0:
                continue
            A = np.hstack([-lk.Jx, np.eye(d)])
            idx = np.r_[col_x[lk.rf]:col_x[lk.rf] + dp, col_l[k]:col_l[k] + d]
            exact = np.linalg.eigvalsh(A @ P[np.ix_(idx, idx)] @ A.T)[-1]
            T = rp.pose_matrices(np.array([lk.rf]))[0]
            o = T[:d, :d].T @ (lk.wm - T[:d, 3])
            ratios.append(exact / (held(rp, np.array([k]), lk.rf, lk.wm, float(o @ o))[0] / candidates.HELD_SAFETY))
        hold(rp, looks, pairs, P, col_x, col_l)

    monkeypatch.setattr(IncrementalGraph, "joint_covariance", counting)
    monkeypatch.setattr(candidates, "hold", checking)
    if not cut:
        monkeypatch.setattr(candidates, "held_bound", lambda rp, ids, *a: np.full(len(ids), np.inf))
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    monkeypatch.undo()
    return res, sum(asked), np.array(ratios)


@pytest.mark.parametrize("scene", [{"preset": "aliasing", "seed": 0}, {"preset": "tiles", "tiles": 3, "seed": 0},
                                   {"preset": "office3d", "seed": 0}])
def test_the_held_bound_changes_no_decision(monkeypatch, scene):
    """On the aliasing office (rows of identical chairs, loops), three tiles of the tiled scene and the hand-held
    office (SE(3)): the held bound is above the exact relative covariance of every pairing with a held marginal
    (all of them tested, none cut), the map is the same bit for bit with and without cutting by it, and on the
    tiles the Bayes tree is asked for a third fewer objects (the offices are too small for the absolute bounds to
    be loose)."""
    log = simulate(SimulateConfig.model_validate(scene))
    cut, asked_cut, _ = _run(log, monkeypatch, cut=True)
    full, asked_full, ratios = _run(log, monkeypatch, cut=False)
    # the linearized model's bound without HELD_SAFETY: above the exact one up to the relinearization since it was
    # held (the largest ratios, 1.003-1.006, are of marginals held at the same reference pose; the factor is 1.5)
    assert len(ratios) > 50 and ratios.max() <= 1.05 and np.quantile(ratios, 0.99) < 1.0, (len(ratios), ratios.max())
    np.testing.assert_array_equal(cut.associations.to_numpy(), full.associations.to_numpy())
    np.testing.assert_array_equal(cut.poses.to_numpy(), full.poses.to_numpy())
    np.testing.assert_array_equal(cut.objects.to_numpy(), full.objects.to_numpy())
    assert asked_cut <= asked_full
    if scene["preset"] == "tiles":
        assert asked_cut < 0.8 * asked_full, (asked_cut, asked_full)


def test_the_path_bound_is_above_the_relative_marginal(monkeypatch):
    """refine's gate on a pair of objects (`refine._path_bound`: one measurement of each, from the frames nearest
    in time, and the odometry between them) is above the solved graph's relative covariance of every pair of
    objects that never share a frame, on the paper's scene (planar) and the hand-held office (SE(3)); and the
    relative covariances of many pairs from one joint marginal are each pair's own."""
    from npslam_cli.core.optimize import np_graph, refine

    ratios: list[float] = []
    merge = refine.merge_duplicates

    def checking(p, sol, assign, keep, *args):
        d = p.dim
        kept = sorted(k for k, v in keep.items() if v and k in sol.locations)
        drift = Drift(sol.poses[:, :d], p.sigma_xy, p.sigma_theta)
        rows = {k: np.flatnonzero(assign == k) for k in kept}
        some = [(a, b) for a in kept[:6] for b in kept[:6] if a < b]  # one joint marginal for many pairs: the same
        for (a, b), C in zip(some, sol.graph.relative_object_covariances(some), strict=True):
            np.testing.assert_allclose(C, sol.graph.relative_object_covariance(a, b), rtol=1e-6, atol=1e-12)
        for a in kept:
            for b in kept:
                ma, mb = rows[a], rows[b]
                if a >= b or set(p.frame_index[ma].tolist()) & set(p.frame_index[mb].tolist()):
                    continue
                exact = np.linalg.eigvalsh(sol.graph.relative_object_covariance(a, b)[:d, :d])[-1]
                var = [float(np.linalg.eigvalsh(p.factor_covs[m][:, :d, :d])[:, -1].max()) for m in (ma, mb)]
                bound = refine._path_bound(drift, np.unique(p.frame_index[ma]), np.unique(p.frame_index[mb]), *var,
                                           float((p.offset[mb] ** 2).sum(axis=1).max()))
                ratios.append(exact / (bound / refine.PATH_SAFETY))
        return merge(p, sol, assign, keep, *args)

    monkeypatch.setattr(np_graph, "merge_duplicates", checking)
    for scene in ({"preset": "paper", "seed": 0}, {"preset": "office3d", "seed": 0}):
        log = simulate(SimulateConfig.model_validate(scene))
        optimize(log, log.odometry, OptimizeConfig(method="np-graph", max_iters=4))
    assert len(ratios) > 200 and max(ratios) < 1.0, (len(ratios), max(ratios))

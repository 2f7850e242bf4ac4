"""Merges that hold only together (core/optimize/joint_merges.py): a stretch of the trajectory settled in a wrong
basin, two objects re-observed there mapped twice, each pair refused by the linearised test; one re-solve with
both merged shows they are one."""

from __future__ import annotations

from functools import cache

import numpy as np

from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.optimize import np_graph, optimize, prepare
from npslam_cli.core.optimize.joint_merges import _given_back, merge_jointly
from npslam_cli.core.optimize.problem import base_log_density, solve
from npslam_cli.core.optimize.refine import keep_flags
from npslam_cli.reporting.metrics import evaluate
from npslam_cli.sources.simulate import simulate


@cache
def _log(**kw):
    return simulate(SimulateConfig(**kw))


def test_two_merges_that_hold_only_together_are_taken(monkeypatch):
    """Hard preset, odometry at twice the stated noise, seed 0: without the joint move np-graph leaves two cups
    mapped twice (17 objects for 15, the stretch between them 1.1 m off); with it, 15 objects, every one matched,
    and an ATE within 1.2x the oracle's."""
    log = _log(preset="hard", seed=0, odom_noise_scale=2.0)
    calls = []

    def checked(p, sol, assign, keep, *a):  # each try is on the solve of the association it is given (its ids)
        inliers = np.array([k if keep.get(int(k), False) else -1 for k in assign])
        assert np.array_equal(sol.assign, inliers)
        out = merge_jointly(p, sol, assign, keep, *a)
        calls.append(out[1])
        return out

    monkeypatch.setattr(np_graph, "merge_jointly", checked)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    assert calls and calls[0] == 2  # the two cups, as one group
    m = evaluate(res, log)
    oracle = evaluate(optimize(log, log.odometry, OptimizeConfig(method="oracle")), log)
    assert len(res.objects) == 15 and m["matched"] == 15
    assert m["ate_rmse"] <= 1.2 * oracle["ate_rmse"], (m["ate_rmse"], oracle["ate_rmse"])
    monkeypatch.setattr(np_graph, "merge_jointly", lambda p, sol, assign, *a: (assign, 0))
    alone = optimize(log, log.odometry, OptimizeConfig(method="np-graph", noise={"orders": "forward"}))
    assert len(alone.objects) == 17  # each merge alone is refused (in time order: played backwards the log ends right)


def test_a_log_whose_noise_is_as_stated_is_not_tried_for_joint_merges(monkeypatch):
    """The trials are whole-map solves; a wrong basin is the work of a first pass whose model was tighter than the data,
    so where the estimate finds the stated noise right (paper, seed 0) only the pairs that merge_duplicates found
    blocked by a frame they share may be tried, never the joint ones. Told not to estimate, it tries them."""
    log = _log(preset="paper", seed=0)
    calls = []

    def counted(p, sol, assign, keep, ev, alpha, cfg, log_p0, passes, blocked=None):
        calls.append(blocked)
        return assign, 0

    monkeypatch.setattr(np_graph, "merge_jointly", counted)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    assert res.noise["estimated"] and all(b is not None for b in calls)
    calls.clear()
    optimize(log, log.odometry, OptimizeConfig(method="np-graph", noise={"estimate": False}))
    assert calls and calls[0] is None


def test_a_merge_blocked_by_a_frame_the_two_share_is_tried_with_a_solve(monkeypatch):
    """Hard preset at its stated noise, seed 15: a cup's late pass became an object of its own and took a false positive
    from a frame in which the cup was also detected, so merge_duplicates could not join the two (one detection per
    frame), though its test favours it (log odds 6.5). The trial releases that frame's two detections, gives the cup's
    back on the merged solve, and the group is taken: 15 objects, every one matched, the ATE within 1.2x the
    oracle's; without it, 16 objects."""
    log = _log(preset="hard", seed=15)
    tried = []

    def checked(p, sol, assign, keep, *a):
        out = merge_jointly(p, sol, assign, keep, *a)
        tried.append((a[-1] is not None, out[1]))
        return out

    monkeypatch.setattr(np_graph, "merge_jointly", checked)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    assert (True, 1) in tried  # a blocked pair, merged
    m = evaluate(res, log)
    oracle = evaluate(optimize(log, log.odometry, OptimizeConfig(method="oracle")), log)
    assert len(res.objects) == 15 and m["matched"] == 15
    assert m["ate_rmse"] <= 1.2 * oracle["ate_rmse"], (m["ate_rmse"], oracle["ate_rmse"])
    monkeypatch.setattr(np_graph, "merge_jointly", lambda p, sol, assign, *a: (assign, 0))
    assert len(optimize(log, log.odometry, OptimizeConfig(method="np-graph")).objects) == 16


def test_the_true_association_has_nothing_to_merge_jointly():
    """On the paper scene's true association no group of merges beats it: the association comes back as it was."""
    log = _log(preset="paper", seed=0)
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    gt = p.gt_object.astype(np.int64)
    assign = np.where(gt >= 0, gt, gt.max() + 1 + np.arange(len(gt)))
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    keep = keep_flags(assign, ev, alpha, cfg)
    inliers = np.array([k if keep.get(int(k), False) else -1 for k in assign])
    sol = solve(p, p.odometry, inliers, cfg)
    w, _ = p.world(p.odometry)
    out, n = merge_jointly(p, sol, assign, keep, ev, alpha, cfg, base_log_density(w, cfg.base_margin), assign)
    assert n == 0
    np.testing.assert_array_equal(out, assign)


def test_a_merged_object_the_release_left_out_of_the_solve_takes_nothing_back():
    """The release can leave the merged object too few measurements to be kept (or pruned): it is not in the
    trial's solve, and nothing is given back to it (the group is scored with every released detection new)."""
    log = _log(preset="paper", seed=0)
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    gt = p.gt_object.astype(np.int64)
    assign = np.where(gt >= 0, gt, -1)
    sol = solve(p, p.odometry, assign, cfg)
    mine = np.flatnonzero(gt == 0)
    other = next(j for i in mine for j in np.flatnonzero((p.frame_index == p.frame_index[i]) & (gt > 0)))
    released = np.sort([next(i for i in mine if p.frame_index[i] == p.frame_index[other]), other])
    assert _given_back(p, sol, released, 0, -5.0, 1.0).tolist() == [released[gt[released] == 0][0]]  # one per frame
    assert len(_given_back(p, sol, released, 10**6, -5.0, 1.0)) == 0

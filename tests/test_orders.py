"""np-graph's second search, on the log played backwards (core/optimize/orders.py), and the evidence that chooses
between the two answers (core/optimize/evidence.py)."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.geometry import from_matrices, to_matrices
from npslam_cli.core.optimize import optimize, prepare
from npslam_cli.core.optimize.clock import shift_frames
from npslam_cli.core.optimize.evidence import Answer, compare
from npslam_cli.core.optimize.noise import stated_noise
from npslam_cli.core.optimize.orders import noise_forward, played_backwards, poses_forward, to_forward
from npslam_cli.core.optimize.problem import base_log_density
from npslam_cli.core.optimize.refine import keep_flags, prune_false_positives
from npslam_cli.reporting.metrics import evaluate
from npslam_cli.sources.simulate import simulate


@cache
def _log(**kw):
    return simulate(SimulateConfig(**kw))


def _problem(**kw):
    log = _log(**kw)
    cfg = OptimizeConfig(method="np-graph")
    return log, prepare(log, cfg), cfg


def test_the_log_played_backwards_twice_is_the_log():
    _, p, _ = _problem(seed=0)
    back, poses, perm = played_backwards(p, p.odometry)
    assert np.array_equal(back.frame_index, len(p.odometry) - 1 - p.frame_index[perm])
    assert np.all(np.diff(back.frame_index) >= 0)  # its rows in its own time order
    stamps = back.frames["stamp"].to_numpy()
    assert np.all(np.diff(stamps) > 0) and np.allclose(stamps[::-1], stamps.max() + stamps.min()
                                                      - p.frames["stamp"].to_numpy())
    again, poses2, perm2 = played_backwards(back, poses)
    rows = perm[perm2]
    assert np.array_equal(rows, np.arange(len(rows))) and np.array_equal(again.frame_index, p.frame_index)
    assert np.allclose(poses2, p.odometry) and np.allclose(again.odometry, p.odometry)
    for name in ("offset", "cov", "score", "label", "gt_object"):
        assert np.array_equal(getattr(again, name), getattr(p, name)), name
        assert np.array_equal(to_forward(getattr(back, name), perm), getattr(p, name)), name
    assert np.array_equal(again.frames["frame"].to_numpy(), p.frames["frame"].to_numpy())


def test_poses_played_backwards_come_back_in_the_forward_gauge():
    """The reversed search holds its own first pose (the forward's last) wherever its prior put it: a rigid motion
    of its whole trajectory (turned about z and moved) comes back onto the forward gauge."""
    _, p, _ = _problem(seed=0)
    _, poses, _ = played_backwards(p, p.odometry)
    c, s_ = np.cos(0.7), np.sin(0.7)
    M = np.array([[c, -s_, 0.0, 3.0], [s_, c, 0.0, -1.5], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    moved = from_matrices(M[None] @ to_matrices(poses))
    assert np.allclose(to_matrices(poses_forward(moved, p.odometry[0])), to_matrices(p.odometry), atol=1e-9)


@pytest.mark.parametrize("offset", [1, 2, -3])
def test_a_clock_error_runs_the_other_way_backwards(offset):
    """A detection attached `offset` frames later in the reversed log is attached `offset` frames earlier in the
    forward one: noise_forward negates the estimate, and the frames agree row by row."""
    _, p, _ = _problem(seed=0)
    back, _, perm = played_backwards(p, p.odometry)
    T = len(p.odometry)
    assert np.array_equal(shift_frames(back, offset).frame_index, T - 1 - shift_frames(p, -offset).frame_index[perm])
    assert noise_forward(replace(stated_noise(back), frame_offset=offset)).frame_offset == -offset


def _answer(p, assign, cfg, ev, alpha, log_p0):
    inl = prune_false_positives(assign, keep_flags(assign, ev, alpha, cfg))
    return Answer(assign, inl, assign.copy(), p.odometry, stated_noise(p))


@pytest.mark.parametrize("wrong", ["merged", "split"])
def test_the_true_association_has_more_evidence_than_a_wrong_one(wrong):
    """Two objects of one class made one, or one object cut in two at the middle of the log: either has less
    evidence than the truth, with the poses solved for each."""
    _, p, cfg = _problem(seed=0)
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    log_p0 = base_log_density(p.world(p.odometry)[0], cfg.base_margin)
    truth = p.gt_object.copy()
    fp = truth < 0
    truth[fp] = truth.max() + 1 + np.arange(int(fp.sum()))
    bad = truth.copy()
    if wrong == "merged":
        a = int(p.gt_object[0])
        b = next(int(k) for k in np.unique(p.gt_object[p.gt_object >= 0])
                 if k != a and p.label[p.gt_object == k][0] == p.label[p.gt_object == a][0])
        bad[truth == b] = a
    else:
        rows = np.flatnonzero(truth == int(p.gt_object[0]))
        bad[rows[len(rows) // 2:]] = truth.max() + 1
    good, worse = compare(p, [_answer(p, truth, cfg, ev, alpha, log_p0), _answer(p, bad, cfg, ev, alpha, log_p0)],
                          cfg, ev, alpha, log_p0)
    assert good > worse, (good, worse)


def test_a_wrong_first_loop_closure_is_searched_the_other_way():
    """paper, odometry drawn at 2x the stated, seed 2: in time order the incremental association committed a wrong
    loop closure under a noise it had not yet seen was low (19 objects, none matched, ATE 1.26 m); played
    backwards it closes the loops right, and that answer has the higher evidence (15 of 15, the oracle's ATE)."""
    log = _log(seed=2, odom_noise_scale=2.0)
    ora = evaluate(optimize(log, log.odometry, OptimizeConfig(method="oracle")), log)
    one = evaluate(optimize(log, log.odometry, OptimizeConfig(method="np-graph", noise={"orders": "forward"})), log)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    both = evaluate(res, log)
    assert one["matched"] < 15  # the case this is for
    assert res.noise["search"]["order"] == "backward"
    assert both["n_objects"] == 15 and both["matched"] == 15, both
    assert both["ate_rmse"] <= 1.2 * ora["ate_rmse"], (both["ate_rmse"], ora["ate_rmse"])


@pytest.mark.parametrize("kw", [{}, {"odom_noise_scale": 0.5}, {"meas_noise_scale": 0.5}])
def test_a_log_whose_noise_is_not_understated_is_searched_once(kw):
    """As stated, or overstated (drawn at half of it: the model's decisions err on the safe side): one search; the
    estimate still finds the lower noise."""
    log = _log(seed=0, **kw)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    assert res.noise["search"] == {"order": "forward"}
    if kw:
        key = "odom_sigma_xy" if "odom_noise_scale" in kw else "meas_sigma"
        assert res.noise["estimate"][key] < 0.8 * res.noise["stated"][key]


def test_gtsam_failing_in_the_second_search_leaves_the_first_answer(monkeypatch):
    import npslam_cli.core.optimize.np_graph as np_graph

    def fails(*args, **kwargs):
        raise RuntimeError("Indeterminant linear system detected while working near variable 7 (Symbol: x7).")

    log = _log(seed=0)
    cfg = OptimizeConfig(method="np-graph", noise={"orders": "both"})
    monkeypatch.setattr(np_graph, "_played_backwards", fails)
    res = optimize(log, log.odometry, cfg)
    monkeypatch.undo()
    first = optimize(log, log.odometry, OptimizeConfig(method="np-graph", noise={"orders": "forward"}))
    assert res.noise["search"]["order"] == "forward" and res.noise["search"]["backward"].startswith("failed: Indeterminant")
    assert np.array_equal(res.associations["object"].to_numpy(), first.associations["object"].to_numpy())

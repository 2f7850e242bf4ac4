"""optimize/scores.py and the refinement's merge move (refine.merge_duplicates): the posterior's terms by the
numbers, the signs of its Occam and prior terms, and a drift-split object that the merge joins."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import drifted, fabricate_log, out_and_back

from npslam_cli.config import NoiseConfig, OptimizeConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.core.optimize import prepare
from npslam_cli.core.optimize.problem import solve
from npslam_cli.core.optimize.refine import merge_duplicates
from npslam_cli.core.optimize.scores import crp_join, crp_merge, crp_new, log_gauss, mahalanobis2, merge_log_odds

ALPHA = dirichlet_prior(2, 0.5, 0.1)
LOG_P0 = math.log(1.0 / 100.0)  # a 10 m x 10 m map


def _counts(label: int, n: int = 12, q: float = 0.9) -> np.ndarray:
    return label_evidence(np.full(n, label), np.full(n, q), 2, True).sum(axis=0)


def test_crp_terms_by_hand():
    """CRP over passes: join log n, new log beta, one object of 3 + 2 passes over two: log(4! / (2! 1!)) - log beta."""
    np.testing.assert_allclose(crp_join(np.array([1, 4])), [0.0, math.log(4)])
    assert crp_new(2.0) == pytest.approx(math.log(2))
    assert crp_merge(3, 2, 1.0) == pytest.approx(math.log(12))
    assert crp_merge(1, 1, 1.0) == pytest.approx(0.0)
    assert crp_merge(1, 1, 2.0) == pytest.approx(-math.log(2))  # a larger concentration favours two objects


def test_gaussian_terms_by_hand():
    """log N(0; 0, s^2 I_2) = -log(2 pi s^2); a residual of 2 s costs 2 more; mahalanobis2 of it is 4."""
    S = 0.3**2 * np.eye(2)
    assert float(log_gauss(np.zeros(2), S)) == pytest.approx(-math.log(2 * math.pi * 0.09))
    r = np.array([0.6, 0.0])
    assert float(log_gauss(r, S)) == pytest.approx(-math.log(2 * math.pi * 0.09) - 2.0)
    assert float(mahalanobis2(r, S)) == pytest.approx(4.0)


def _parts(r: np.ndarray, S: np.ndarray, a: np.ndarray, b: np.ndarray, beta: float = 1.0, log_p0: float = LOG_P0):
    total = merge_log_odds(r, S, 1, 1, a, b, ALPHA, beta, log_p0)
    occam = float(log_gauss(r, S)) - log_p0
    return total, occam, total - occam - crp_merge(1, 1, beta)  # the last: the class evidence


def test_signs_of_the_occam_and_prior_terms():
    """One object over two. Occam: at r = 0 a vaguer relative position (larger S) is weaker evidence; far from
    r = 0 a vaguer one is stronger. The prior: a larger map (smaller p0) favours one object, a larger beta two.
    Class evidence: positive for one label, negative for two."""
    chair, screen = _counts(1), _counts(2)
    tight, loose = 0.05**2 * np.eye(2), 0.5**2 * np.eye(2)
    at0_tight, at0_loose = _parts(np.zeros(2), tight, chair, chair)[1], _parts(np.zeros(2), loose, chair, chair)[1]
    assert at0_tight > at0_loose
    far = np.array([1.0, 0.0])
    assert _parts(far, loose, chair, chair)[1] > _parts(far, tight, chair, chair)[1]
    small_map = merge_log_odds(np.zeros(2), tight, 1, 1, chair, chair, ALPHA, 1.0, math.log(1 / 4.0))
    big_map = merge_log_odds(np.zeros(2), tight, 1, 1, chair, chair, ALPHA, 1.0, math.log(1 / 400.0))
    assert big_map - small_map == pytest.approx(math.log(100))
    assert merge_log_odds(np.zeros(2), tight, 1, 1, chair, chair, ALPHA, 3.0, LOG_P0) == pytest.approx(
        merge_log_odds(np.zeros(2), tight, 1, 1, chair, chair, ALPHA, 1.0, LOG_P0) - math.log(3))
    assert _parts(np.zeros(2), tight, chair, chair)[2] > 0 > _parts(np.zeros(2), tight, chair, screen)[2]


def _split_case(sigma_xy: float, sigma_theta: float):
    """One chair at (0.5, 1) seen on the way out (frames 0-11) and on the way back (frames 90-101); dead
    reckoning drifts 0.4 m along x in between, so the second pass sees it 0.4 m off, and the association has
    it as two objects (0: first pass, 1: second). The solve given that split, and the merge's inputs."""
    truth = out_and_back(51, 0.1, 2.0)
    log = fabricate_log(truth, np.array([[0.5, 1.0]]), ["chair"], max_range=1.2, sigma=0.1,
                        odometry=drifted(truth, 12, 89, 0.4))
    cfg = OptimizeConfig(noise=NoiseConfig(odom_sigma_xy=sigma_xy, odom_sigma_theta=sigma_theta))
    p = prepare(log, cfg)
    assign = (p.frame_index > 50).astype(np.int64)  # the pass is the object
    poses = log.odometry[POSE_COLUMNS].to_numpy(float)
    sol = solve(p, poses, assign, cfg)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    return p, sol, assign, ev, alpha, cfg


def test_merge_joins_a_drift_split_object():
    """With the simulator's odometry noise the 0.4 m offset is what the drift between the passes allows:
    the merge joins the two halves. With near-perfect odometry the same offset is a second object."""
    p, sol, assign, ev, alpha, cfg = _split_case(0.02, 0.01)
    assert (assign == 0).sum() == (assign == 1).sum() == 12
    np.testing.assert_allclose(sol.locations[1][:2] - sol.locations[0][:2], [0.4, 0.0], atol=1e-6)
    merged, n = merge_duplicates(p, sol, assign, {0: True, 1: True}, ev, alpha, cfg, LOG_P0, assign)
    assert n == 1 and set(merged.tolist()) == {0}
    p, sol, assign, ev, alpha, cfg = _split_case(1e-4, 1e-5)
    kept, n = merge_duplicates(p, sol, assign, {0: True, 1: True}, ev, alpha, cfg, LOG_P0, assign)
    assert n == 0 and np.array_equal(kept, assign)
    # an object that is not kept (a false positive) is never merged
    _, n = merge_duplicates(*_split_case(0.02, 0.01)[:3], {0: True, 1: False}, ev, alpha, cfg, LOG_P0, assign)
    assert n == 0

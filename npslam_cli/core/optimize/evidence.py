"""The evidence of a whole answer: how well an association, with the noise it was solved with, explains the log.

Two searches of the same log (np_graph: the incremental association in time order and played backwards) can end in
different associations, each with its own estimated noise. They are compared by the same objective every decision
of the method scores locally (refine.py, joint_merges.py), summed over the whole map:

    log p(Z, A | noise) ~ -E + sum_i -1/2 log |2 pi R_i| + (T - 1) (-1/2 log |2 pi Q|)     (the graph's Gaussians)
                          - 1/2 log |H| + D/2 log 2 pi + K log p0                             (Laplace over poses, objects)
                          + sum over objects [log B(alpha + c_k) - log B(alpha)]              (class, Dirichlet-categorical)
                          + K log beta + sum_k log G(t_k) - log G(beta + n) + log G(beta)    (CRP over passes)

E is the solved graph's error (1/2 the whitened squared residuals), R_i each measurement factor's covariance
(Cartesian, as the log states it), Q the odometry step's, H the information of all D solved variables (gtsam's
elimination: log |R| of the square-root information is 1/2 log |H|), p0 the base density, c_k an object's label
counts and t_k its passes. An object pruned as a false positive is not in the graph; its detections are its own
Laplace term at the solved poses (the same integral, with the poses held). The normalisers make answers solved
with different noise comparable (a type-II likelihood: a noise inflated to absorb wrong closures pays for it).
What it leaves out: the negative evidence of `p_detect` (objects in view and not detected), which no decision
scores either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.optimize.noise import NoiseEstimate, with_noise
from npslam_cli.core.optimize.problem import Problem, Solution, solve
from npslam_cli.core.optimize.scores import log_mvbeta
from npslam_cli.timing import timed

_LOG_2PI = float(np.log(2.0 * np.pi))


def _pruned_terms(p: Problem, poses: np.ndarray, rows: np.ndarray, log_p0: float) -> float:
    """log p0 + log of the integral over its location of an object's Gaussians, at fixed poses."""
    d = p.dim
    w, c = p.world(poses, factors=True)
    w, c = w[rows], c[rows]
    info = np.linalg.inv(c)
    P = np.linalg.inv(info.sum(axis=0))
    mean = P @ np.einsum("nij,nj->i", info, w)
    r = w - mean
    quad = float(np.einsum("ni,nij,nj->", r, info, r))
    return (log_p0 - 0.5 * quad - 0.5 * float(np.sum(np.linalg.slogdet(c)[1])) - 0.5 * len(rows) * d * _LOG_2PI
            + 0.5 * d * _LOG_2PI + 0.5 * float(np.linalg.slogdet(P)[1]))


def _class_terms(assign: np.ndarray, ev: np.ndarray, alpha: np.ndarray) -> float:
    """sum over objects of log B(alpha + c_k) - log B(alpha), B the multivariate beta."""
    ids, inv = np.unique(assign, return_inverse=True)
    counts = np.zeros((len(ids), ev.shape[1]))
    np.add.at(counts, inv, ev)
    return float(np.sum(log_mvbeta(alpha[None, :] + counts)) - len(ids) * float(log_mvbeta(alpha)[0]))


def _crp_terms(assign: np.ndarray, passes: np.ndarray, beta: float) -> float:
    """The CRP's log probability of the partition of passes the association makes (a pass split between objects
    counts once for each)."""
    pairs = np.unique(np.stack([assign, passes], axis=1), axis=0)
    _, t = np.unique(pairs[:, 0], return_counts=True)
    n = int(t.sum())
    return float(len(t) * np.log(beta) + np.sum(gammaln(t)) - gammaln(beta + n) + gammaln(beta))


@timed("evidence")
def log_evidence(p: Problem, sol: Solution, assign: np.ndarray, inliers: np.ndarray, passes: np.ndarray,
                 ev: np.ndarray, alpha: np.ndarray, beta: float, log_p0: float) -> float:
    """The answer's log evidence (module docstring): `sol` the graph of `inliers` (assign, -1 where pruned) on `p`,
    `assign` every detection's object, `passes` every detection's pass."""
    d = p.dim
    n_odo = max(len(sol.poses) - 1, 0)
    q = p.odometry_step(1)[1].sigmas() if n_odo else np.zeros(0)
    rows = np.flatnonzero(inliers >= 0)
    covs = p.factor_covs[rows][:, :d, :d]
    gauss = (-sol.error - 0.5 * float(np.sum(np.linalg.slogdet(covs)[1])) - 0.5 * len(rows) * d * _LOG_2PI
             - 0.5 * n_odo * float(np.sum(np.log(np.asarray(q) ** 2)) + len(q) * _LOG_2PI))
    n_vars = len(sol.poses) * (3 if p.planar else 6) + len(sol.locations) * d
    laplace = -sol.graph.half_log_det_information() + 0.5 * n_vars * _LOG_2PI + len(sol.locations) * log_p0
    pruned = sum(_pruned_terms(p, sol.poses, np.flatnonzero((assign == k) & (inliers < 0)), log_p0)
                 for k in np.unique(assign[inliers < 0]).tolist())
    return gauss + laplace + pruned + _class_terms(assign, ev, alpha) + _crp_terms(assign, passes, beta)


@dataclass(frozen=True)
class Answer:
    """A search's answer: every detection's object and pass, the inliers (-1: pruned), its solved poses and noise."""

    assign: np.ndarray
    inliers: np.ndarray
    passes: np.ndarray
    poses: np.ndarray
    noise: NoiseEstimate


def compare(stated: Problem, answers: list[Answer], cfg: OptimizeConfig, ev: np.ndarray, alpha: np.ndarray,
            log_p0: float) -> list[float]:
    """Each answer's log evidence averaged over every answer's noise: an association is scored under each noise
    hypothesis the searches settled on, so what a noise costs whatever the association (its normalisers) cancels,
    and an association is not preferred for the noise it inflated to absorb its own wrong closures. The CRP counts
    the first answer's passes for all (the same customers: a search that cut its passes otherwise scores apart
    from its association); each answer's own passes shape its graph (the error a look shares)."""
    out = []
    for a in answers:
        total = 0.0
        for n in answers:
            p = with_noise(stated, n.noise, a.passes)
            total += log_evidence(p, solve(p, a.poses, a.inliers, cfg), a.assign, a.inliers, answers[0].passes, ev,
                                  alpha, cfg.dp_concentration, log_p0)
        out.append(total / len(answers))
    return out

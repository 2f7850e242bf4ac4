"""A clock error between the detections and the poses (`optimize.noise.max_frame_offset`): every detection logged a
constant number of frames after the pose it was seen from (a latency between camera and odometry, a log read one
row off). It is not noise, but read as noise it comes out as odometry noise (a detection moves with the robot's
step and turn) and biases the map. Within a pass the robot's motion changes, so the pairs of a tracklet
(`pairs.tracklet_pairs`) fit best with each detection on the pose it was seen from: `estimate_frame_offset` scores
them with every detection shifted one frame more at a time while their likelihood under the fitted noise rises,
and keeps the shift whose gain over none passes a chi-square test at `trim` (1 degree of freedom), the gain divided
by the pairs' overlap (lags 1, 2, 4, ... of one tracklet share detections: `_overlap`). docs/method.md, "A clock
error between detections and poses"."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from npslam_cli.core.optimize.pairs import drift_components, in_time_order, tracklet_pairs
from npslam_cli.core.optimize.problem import Problem
from npslam_cli.core.optimize.scores import chi2

PairNoise = tuple[dict[str, float], float, float] | None  # class variance scales, odometry sigmas (None: no estimate)


def shift_frames(p: Problem, offset: int) -> Problem:
    """The problem with every detection attached to the pose `offset` frames from its own (clipped to the log)."""
    if not offset:
        return p
    return replace(p, frame_index=np.clip(p.frame_index + offset, 0, len(p.odometry) - 1), _factors={},
                   last_solution=None)


def _overlap(members: list[np.ndarray], n_pairs: int) -> float:
    """How many times the pairs of `tracklet_pairs` count each independent difference in a tracklet (its n - 1)."""
    independent = sum(len(m) - 1 for m in members if len(m) >= 3)
    return max(n_pairs / max(independent, 1), 1.0)


def estimate_frame_offset(p: Problem, poses: np.ndarray, members: list[np.ndarray], noise: PairNoise,
                          max_offset: int, start: int = 0, min_pairs: int = 30, trim: float = 0.999) -> tuple[int, float]:
    """The shift (frames, within +-max_offset) that attaches each detection to the pose it was seen from, and its
    overlap-corrected likelihood gain over none (module docstring), under `noise` (fitted at `start`): a
    climb from `start` one frame at a time while the pairs' likelihood rises; 0 where no shift passes the test."""
    ii, jj = tracklet_pairs(members)
    if max_offset <= 0 or len(ii) < min_pairs or noise is None:
        return 0, 0.0
    ll: dict[int, float] = {}

    def at(d: int) -> float:
        if d not in ll:
            ll[d] = _pair_loglik(shift_frames(p, d), poses, ii, jj, noise, trim)
        return ll[d]

    for step in (-1, 1):
        d = start
        while abs(d + step) <= max_offset and at(d + step) > at(d):
            d += step
    best = max(ll, key=lambda d: (ll[d], -abs(d)))
    gain = (ll[best] - at(0)) / _overlap(members, len(ii))
    return (best, float(gain)) if gain >= chi2.ppf(trim, 1) else (0, float(gain))


def _pair_loglik(p: Problem, poses: np.ndarray, ii: np.ndarray, jj: np.ndarray,
                 noise: tuple[dict[str, float], float, float], trim: float) -> float:
    """The pairs' log-likelihood under `noise` (class variance scales, odometry sigmas), trimmed: a pair beyond the
    chi-square `trim` bound counts the bound, so that a wrong pairing weighs the same at every shift."""
    w, c = p.world(poses)
    ii, jj, a, b = in_time_order(p.frame_index, ii, jj)
    class_scale, sigma_xy, sigma_theta = noise
    scale = p.per_class(class_scale)
    odo_xy, odo_th = drift_components(poses[:, :p.dim], a, b, w[jj])
    C = (scale[ii, None, None] * c[ii] + scale[jj, None, None] * c[jj] + sigma_xy**2 * odo_xy
         + sigma_theta**2 * odo_th)
    r = w[jj] - w[ii]
    m2 = np.einsum("pi,pij,pj->p", r, np.linalg.inv(C), r)
    return float(-0.5 * np.minimum(m2, chi2.ppf(trim, p.dim)).sum() - 0.5 * np.linalg.slogdet(C)[1].sum())

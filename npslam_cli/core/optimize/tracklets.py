"""Association level 1: detections to tracklets, one pass in time order.

Within a pass (a run of frames in which an object stays in view, or was seen a few frames ago)
the drift between two detections of it is small, so detections group cleanly: each frame's
detections are matched to the tracklets seen within the last `pass_gap` frames by the same CRP
score the method uses (log n_k + Gaussian + Dirichlet predictive, against log beta + log p0 +
the prior predictive for a new tracklet), one detection per tracklet per frame (Hungarian).
The Gaussian's covariance is the two measurement noises plus the odometry drift since the
tracklet was last seen, which is what makes this safe on any trajectory: it never compares
detections across a loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npslam_cli.core.assignment import min_cost_assignment
from npslam_cli.core.class_model import log_predictive
from npslam_cli.core.optimize.problem import Problem
from npslam_cli.core.optimize.scores import Drift, chi2, log_gauss, mahalanobis2
from npslam_cli.timing import timed

RECENT = 5  # a tracklet's position is the mean of its last RECENT detections (the least drift)
_NO = 1e9


@dataclass
class Tracklets:
    """Detections grouped into passes: `of[i]` is the tracklet of detection i."""

    of: np.ndarray
    members: list[np.ndarray]  # detection indices, in time order

    def __len__(self) -> int:
        return len(self.members)


@timed("association")
def build_tracklets(p: Problem, poses: np.ndarray, ev: np.ndarray, alpha: np.ndarray, beta: float,
                    log_p0: float, gate: float, gap: int, soft: bool) -> Tracklets:
    """Group the detections into tracklets under the poses `poses` (dead reckoning is enough)."""
    n = len(p.det)
    w, c = p.world(poses)
    d = p.dim
    drift = Drift(poses[:, :d], p.sigma_xy, p.sigma_theta)
    thresh = chi2.ppf(gate, d)
    of = np.full(n, -1, dtype=np.int64)
    members: list[list[int]] = []
    counts: list[np.ndarray] = []
    last: list[int] = []
    active: list[int] = []
    order = np.argsort(p.frame_index, kind="stable")
    bounds = np.flatnonzero(np.diff(p.frame_index[order])) + 1
    new_score = np.log(beta) + log_p0 + _prior_predictive(alpha, p.label, p.score, soft)
    eye = np.eye(d)[None]
    for idx in np.split(order, bounds) if n else []:
        f = int(p.frame_index[idx[0]])
        active = [k for k in active if last[k] >= f - gap]
        sc = np.full((len(idx), len(active)), -_NO)
        if active:
            recent = [members[k][-RECENT:] for k in active]
            mu = np.stack([w[m].mean(axis=0) for m in recent])
            ck = np.stack([c[m].mean(axis=0) / len(m) for m in recent])
            dv = drift.variance(np.array([last[k] for k in active]), np.full(len(active), f))
            cnt = np.stack([counts[k] for k in active])
            lognk = np.log(np.array([len(members[k]) for k in active], float))
            S = c[idx][:, None] + (ck + dv[:, None, None] * eye)[None]  # (detections, active, d, d)
            r = w[idx][:, None] - mu[None]
            ok = mahalanobis2(r, S) <= thresh
            for a in np.flatnonzero(ok.any(axis=1)):
                i = int(idx[a])
                lp = log_predictive(alpha, cnt, int(p.label[i]), float(p.score[i]), soft)
                sc[a] = np.where(ok[a], lognk + log_gauss(r[a], S[a]) + lp, -_NO)
        if len(idx) == 1 and not active:
            rows, cols = np.zeros(1, np.int64), np.zeros(1, np.int64)  # one detection, nothing to match: new
        else:
            # columns: the active tracklets, then one "new tracklet" column per detection
            cost = np.full((len(idx), len(active) + len(idx)), _NO)
            cost[:, : len(active)] = -sc
            cost[np.arange(len(idx)), len(active) + np.arange(len(idx))] = -new_score[idx]
            rows, cols = min_cost_assignment(cost)
        for a, col in zip(rows, cols, strict=True):
            i = int(idx[a])
            if col < len(active) and sc[a, col] > -_NO / 2:
                k = active[col]
            else:
                k = len(members)
                members.append([])
                counts.append(np.zeros(ev.shape[1]))
                last.append(f)
                active.append(k)
            of[i] = k
            members[k].append(i)
            counts[k] = counts[k] + ev[i]
            last[k] = f
    return Tracklets(of, [np.array(m, dtype=np.int64) for m in members])


def _prior_predictive(alpha: np.ndarray, labels: np.ndarray, scores: np.ndarray, soft: bool) -> np.ndarray:
    """log of each detection's label under the Dirichlet prior alone (class_model.log_predictive with no counts)."""
    pred_s = alpha[labels] / alpha.sum()
    if not soft:
        return np.asarray(np.log(pred_s))
    return np.asarray(np.log(scores * pred_s + (1.0 - scores) * alpha[0] / alpha.sum()))

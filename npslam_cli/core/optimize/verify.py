"""Decisions checked after the solve: nothing stays committed only because it was committed first.

A loop closure, merge or tracklet join puts one more pass of detections on an object. After the batch solve
each pass of an object must still fit it: the mean of its world points (under the solved poses) lies at the
object within its noise, r = mean_i (w_i - l_k) ~ N(0, mean_i C_i / n + sigma_local^2 I), C_i the covariance of
i's factor in the graph (with an error the pass shares, looks.py, its mean's covariance is C (s_c / n + s_b)). A wrong closure the
solve could not bend the trajectory far enough to fit leaves its pass (or the passes it was forced onto) far
off; the worst such pass of each object is detached, a new object of its own, and the next round's solve,
association and merge decide it again (`np_graph.run_np_graph`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from npslam_cli.core.optimize.problem import Problem, Solution
from npslam_cli.core.optimize.scores import chi2


def undo_inconsistent(p: Problem, sol: Solution, assign: np.ndarray, passes: np.ndarray, local_sigma: float,
                      significance: float, active: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """The association with, for each object of the solve that has two or more passes, its worst pass detached
    when that pass is inconsistent with the solved object (module docstring); and how many were detached.
    `passes`: the tracklet of each detection; `significance`: of the test (`optimize.undo_p`; 0: nothing is
    undone); `active`: the detections in the graph (default assign >= 0)."""
    if significance <= 0:
        return assign, 0
    on = (assign >= 0) if active is None else active
    idx = np.flatnonzero(on & np.isin(assign, list(sol.locations)))
    if not len(idx):
        return assign, 0
    groups, inv, m2 = pass_residuals(p, sol, assign, passes, idx, local_sigma)
    bound = chi2.ppf(1.0 - significance, p.dim)
    out = assign.copy()
    next_id = int(assign.max()) + 1
    undone = 0
    objects, passes_per = np.unique(groups[:, 0], return_counts=True)
    for k in objects[passes_per > 1].tolist():
        rows = np.flatnonzero(groups[:, 0] == k)
        worst = rows[np.argmax(m2[rows])]
        if m2[worst] <= bound:
            continue
        out[idx[inv == worst]] = next_id
        next_id += 1
        undone += 1
    return out, undone


def pass_residuals(p: Problem, sol: Solution, assign: np.ndarray, passes: np.ndarray, idx: np.ndarray,
                   local_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each (object, pass) among the detections `idx` of the solve: the groups (G, 2), each detection's group, and
    the squared Mahalanobis distance of the pass's mean to its solved object (module docstring)."""
    d = p.dim
    w, c = p.world(sol.poses, factors=True)  # a pass's mean: C (s_c / n + s_b) with the error it shares (looks.py)
    keys = np.stack([assign[idx], passes[idx]], axis=1)
    groups, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = np.bincount(inv).astype(float)
    mean_w = np.stack([np.bincount(inv, weights=w[idx, a]) for a in range(d)], axis=1) / n[:, None]
    mean_c = np.stack([np.stack([np.bincount(inv, weights=c[idx, a, b]) for b in range(d)], axis=1) for a in range(d)],
                      axis=1) / n[:, None, None]
    loc = np.stack([sol.locations[int(k)][:d] for k in groups[:, 0]])
    r = mean_w - loc
    S = mean_c / n[:, None, None] + local_sigma**2 * np.eye(d)[None]
    return groups, inv, np.einsum("gi,gij,gj->g", r, np.linalg.inv(S), r)


def weigh_passes(p: Problem, sol: Solution, inliers: np.ndarray, passes: np.ndarray) -> tuple[Problem, np.ndarray]:
    """`p` with each pass's factors widened by 1 / w, w = 1 / (1 + m2 / c^2) the Cauchy weight of its mean's
    residual m2 in `sol` (c^2 = chi-square 0.95): one step of iteratively reweighted least squares, with the pass as
    the unit, because the error a pass shares is where a detector's view of an object goes wrong (looks.py: the far
    side of a chair is not the near side). And the weights, per detection (1 for those not in the solve)."""
    wgt = np.ones(len(inliers))
    idx = np.flatnonzero((inliers >= 0) & np.isin(inliers, list(sol.locations)))
    if len(idx) and p.graph_cov is not None:
        _, inv, m2 = pass_residuals(p, sol, inliers, passes, idx)
        wgt[idx] = (1.0 / (1.0 + m2 / chi2.ppf(0.95, p.dim)))[inv]
    cov = p.factor_covs / wgt[:, None, None]
    if p.planar:
        cov[:, 2, 2] = 1.0
    return replace(p, graph_cov=cov, _factors={}, last_solution=None), wgt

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

import numpy as np
from scipy.stats import chi2

from npslam_cli.core.optimize.problem import Problem, Solution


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
    d = p.dim
    w, c = p.world(sol.poses, factors=True)  # a pass's mean: C (s_c / n + s_b) with the error it shares (looks.py)
    bound = chi2.ppf(1.0 - significance, d)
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
    m2 = np.einsum("gi,gij,gj->g", r, np.linalg.inv(S), r)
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

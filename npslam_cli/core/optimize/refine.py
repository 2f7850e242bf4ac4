"""Association level 3: batch refinement once the incremental pass has built a consistent map.

Each iteration is the paper's alternation on the whole log: solve (batch LM, Gaussian),
merge duplicate objects (pairs the incremental pass left apart because the decision was not
clear then), re-associate single detections (CRP sweeps), class posterior and false-positive
pruning. Merges are scored with what the solve gives, not by re-solving per candidate: the log
Bayes factor of one object over two is

    log N(l_a - l_b; 0, P_a-b) - log p0                      (Laplace: their relative marginal)
    + log G(t_a + t_b) - log G(t_a) - log G(t_b) - log beta  (CRP over passes: t = tracklets)
    + log B(alpha + c_a + c_b) - log B(alpha + c_a) - log B(alpha + c_b) + log B(alpha)  (class)

and a merge is taken when it exceeds `closure_log_odds` and the two never share a frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.class_model import class_posterior
from npslam_cli.core.optimize.problem import Problem, Solution
from npslam_cli.core.optimize.scores import chi2, merge_log_odds
from npslam_cli.timing import timed


@timed("class_posterior")
def keep_flags(assign: np.ndarray, ev: np.ndarray, alpha: np.ndarray, cfg: OptimizeConfig) -> dict[int, bool]:
    """Step 4: an object stays when its label-0 posterior is at most tau and it has enough measurements."""
    if not len(assign):
        return {}
    K = int(assign.max()) + 1
    counts = np.zeros((K, ev.shape[1]))
    np.add.at(counts, assign, ev)
    sizes = np.bincount(assign, minlength=K)
    post = class_posterior(alpha, counts)
    return {k: bool(sizes[k] > 0 and post[k, 0] <= cfg.tau and sizes[k] >= cfg.min_measurements) for k in range(K)}


@timed("moves")
def merge_duplicates(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                     alpha: np.ndarray, cfg: OptimizeConfig, log_p0: float, passes: np.ndarray) -> tuple[np.ndarray, int]:
    """Join pairs of kept objects of one class whose Bayes factor says they are one (see the module docstring)."""
    d = p.dim
    kept = sorted(k for k, v in keep.items() if v and k in sol.locations)
    if len(kept) < 2:
        return assign, 0
    order = np.argsort(assign, kind="stable")
    kept_ids = np.asarray(kept, dtype=np.int64)
    bounds = np.searchsorted(assign[order], np.stack([kept_ids, kept_ids + 1]))
    members = {k: order[lo:hi] for k, lo, hi in zip(kept, bounds[0].tolist(), bounds[1].tolist(), strict=True)}
    counts = {k: ev[members[k]].sum(axis=0) for k in kept}
    label = {k: int(np.argmax(class_posterior(alpha, counts[k])[0][1:])) for k in kept}
    frames = {k: set(p.frame_index[members[k]].tolist()) for k in kept}
    n_pass = {k: len(np.unique(passes[members[k]])) for k in kept}
    pos = np.stack([sol.locations[k][:d] for k in kept])
    _, pm = sol.graph.marginal_covariances([], kept)
    big = np.array([float(np.linalg.eigvalsh(pm[k][:d, :d])[-1]) for k in kept])
    thresh = chi2.ppf(cfg.merge_gate, d)
    pairs = []
    # the gate r^2 <= thresh * 2 (big_a + big_b) for every pair at once: a k-d tree at the largest reach, then exact
    reach = float(np.sqrt(thresh * 4.0 * big.max()))
    for n, m in sorted(cKDTree(pos).query_pairs(reach)):
        a, b = kept[n], kept[m]
        r = pos[n] - pos[m]
        if label[a] != label[b] or float(r @ r) > thresh * 2.0 * (big[n] + big[m]) or frames[a] & frames[b]:
            continue
        S = sol.graph.relative_object_covariance(a, b)[:d, :d] + cfg.local_sigma**2 * np.eye(d)
        bf = merge_log_odds(r, S, n_pass[a], n_pass[b], counts[a], counts[b], alpha, cfg.dp_concentration, log_p0)
        if bf > cfg.closure_log_odds:
            pairs.append((-bf, a, b))
    used: set[int] = set()
    merged = 0
    assign = assign.copy()
    for _, a, b in sorted(pairs):
        if a in used or b in used:
            continue
        assign[assign == b] = a
        used.update((a, b))
        merged += 1
    return assign, merged

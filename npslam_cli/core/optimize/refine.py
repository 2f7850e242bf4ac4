"""Association level 3: batch refinement once the incremental pass has built a consistent map.

Each iteration is the paper's alternation on the whole log: solve (batch LM, Gaussian),
merge duplicate objects (pairs the incremental pass left apart because the decision was not
clear then), re-associate single detections (CRP sweeps), class posterior and false-positive
pruning. Merges are scored with what the solve gives, not by re-solving per candidate: the log
Bayes factor of one object over two is

    log N(l_a - l_b; 0, P_a-b) - log p0                      (Laplace: their relative marginal)
    + log G(t_a + t_b) - log G(t_a) - log G(t_b) - log beta  (CRP over passes: t = tracklets)
    + log B(alpha + c_a + c_b) - log B(alpha + c_a) - log B(alpha + c_b) + log B(alpha)  (class)

and a merge is taken when it exceeds `closure_log_odds` and the two never share a frame. Pairs are gated at
`merge_gate` on twice the sum of their absolute marginals (an upper bound of their relative covariance), and then
left out without asking the graph when even the best their relative covariance allows cannot take the log ratio
above `closure_log_odds`: S = P_a-b + local_sigma^2 I lies between local_sigma^2 I and B + local_sigma^2 I, with B
the path bound (`_path_bound`: one measurement of each object, from the frames nearest in time, and the odometry
between those frames), so log N(r; 0, S) <= -|r|^2 / (2 (B + local_sigma^2)) - d/2 log(2 pi local_sigma^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.class_model import class_posterior
from npslam_cli.core.optimize.problem import Problem, Solution
from npslam_cli.core.optimize.scores import Drift, chi2, merge_log_odds, merge_prior_odds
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


MAX_SHARED = 2  # frames two objects may have detections in together and still be tried as one (joint_merges.py:
# a false positive or a neighbour's detection that joined one of them)
PATH_SAFETY = 2.0  # `_path_bound`'s allowance for linearization (the bearing-range factors, the drift's levers)


def _path_bound(drift: Drift, fa: np.ndarray, fb: np.ndarray, va: float, vb: float, ob: float) -> float:
    """An upper bound on the largest eigenvalue of Cov(l_a - l_b): l_a - l_b = (l_a - w_a) + (w_a - w_b) + (w_b - l_b)
    with w_a, w_b the points one measurement of each puts them at, from frames f (of a) and g (of b) nearest in
    time. Each measurement's factor alone bounds its term (va, vb: the largest variance of any of the object's
    factors), the odometry between f and g alone the middle one (`Drift.point_variance`, ob the largest squared
    range of b's measurements): a graph with less information than the solved one."""
    i = np.searchsorted(fb, fa)
    lo, hi = fb[np.maximum(i - 1, 0)], fb[np.minimum(i, len(fb) - 1)]
    g = np.where(np.abs(lo - fa) <= np.abs(hi - fa), lo, hi)  # each frame of a's nearest of b's
    n = int(np.argmin(np.abs(g - fa)))
    chain = float(drift.point_variance(fa[n:n + 1], int(g[n]), ob)[0])
    return PATH_SAFETY * (np.sqrt(va) + np.sqrt(chain) + np.sqrt(vb)) ** 2


@dataclass(frozen=True)
class DuplicatePair:
    """Two kept objects of one class the refinement asked the graph about: their difference r in the solved map,
    the log odds of one object over two (`merge_log_odds`, their relative marginal S), the largest log odds any
    relative covariance within the path bound allows (`reach`), and the frames both have a detection in."""

    a: int
    b: int
    r: np.ndarray
    S: np.ndarray
    log_odds: float
    reach: float
    shared: int


def duplicate_pairs(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                    alpha: np.ndarray, cfg: OptimizeConfig, log_p0: float, passes: np.ndarray,
                    max_shared: int = 0) -> list[DuplicatePair]:
    """The pairs of kept objects of one class within the merge gate whose log odds the path bound leaves above
    `closure_log_odds` (the module docstring), sharing at most `max_shared` frames, each scored on the graph."""
    d = p.dim
    kept = sorted(k for k, v in keep.items() if v and k in sol.locations)
    if len(kept) < 2:
        return []
    order = np.argsort(assign, kind="stable")
    kept_ids = np.asarray(kept, dtype=np.int64)
    bounds = np.searchsorted(assign[order], np.stack([kept_ids, kept_ids + 1]))
    members = {k: order[lo:hi] for k, lo, hi in zip(kept, bounds[0].tolist(), bounds[1].tolist(), strict=True)}
    counts = {k: ev[members[k]].sum(axis=0) for k in kept}
    label = {k: int(np.argmax(class_posterior(alpha, counts[k])[0][1:])) for k in kept}
    frames = {k: set(p.frame_index[members[k]].tolist()) for k in kept}
    n_pass = {k: len(np.unique(passes[members[k]])) for k in kept}
    pos = np.stack([sol.locations[k][:d] for k in kept])
    drift = Drift(sol.poses[:, :d], p.sigma_xy, p.sigma_theta)
    fr = {k: np.unique(p.frame_index[members[k]]) for k in kept}
    var = {k: float(np.linalg.eigvalsh(p.factor_covs[members[k]][:, :d, :d])[:, -1].max()) for k in kept}
    rng2 = {k: float((p.offset[members[k]] ** 2).sum(axis=1).max()) for k in kept}
    _, pm = sol.graph.marginal_covariances([], kept)
    big = np.array([float(np.linalg.eigvalsh(pm[k][:d, :d])[-1]) for k in kept])
    thresh = chi2.ppf(cfg.merge_gate, d)
    asked: list[tuple[int, int, np.ndarray, float, int]] = []
    # the gate r^2 <= thresh * 2 (big_a + big_b) for every pair at once: a k-d tree at the largest reach, the
    # labels and that gate in numpy, then the frames and the path bound on the pairs left
    reach = float(np.sqrt(thresh * 4.0 * big.max()))
    nm = cKDTree(pos).query_pairs(reach, output_type="ndarray").reshape(-1, 2)
    nm = nm[np.lexsort((nm[:, 1], nm[:, 0]))]
    lab = np.array([label[k] for k in kept])
    r2 = ((pos[nm[:, 0]] - pos[nm[:, 1]]) ** 2).sum(axis=1)
    nm = nm[(lab[nm[:, 0]] == lab[nm[:, 1]]) & (r2 <= thresh * 2.0 * (big[nm[:, 0]] + big[nm[:, 1]]))]
    loc2 = cfg.local_sigma**2
    peak = -0.5 * d * np.log(2.0 * np.pi * loc2) if loc2 > 0 else np.inf  # log N's largest value with S >= loc2 I
    for n, m in nm.tolist():
        a, b = kept[n], kept[m]
        r = pos[n] - pos[m]
        shared = len(frames[a] & frames[b])
        if shared > max_shared:
            continue
        crp, cls = merge_prior_odds(n_pass[a], n_pass[b], counts[a], counts[b], alpha, cfg.dp_concentration)
        B = _path_bound(drift, fr[a], fr[b], var[a], var[b], rng2[b])
        top = peak - 0.5 * float(r @ r) / (B + loc2) - log_p0 + crp + cls
        if top <= cfg.closure_log_odds:
            continue  # no relative covariance within the bound takes it above the odds asked
        asked.append((a, b, r, top, shared))
    covs = sol.graph.relative_object_covariances([(a, b) for a, b, *_ in asked])
    out = []
    for (a, b, r, top, shared), C in zip(asked, covs, strict=True):
        S = C[:d, :d] + loc2 * np.eye(d)
        bf = merge_log_odds(r, S, n_pass[a], n_pass[b], counts[a], counts[b], alpha, cfg.dp_concentration, log_p0)
        out.append(DuplicatePair(a, b, r, S, bf, top, shared))
    return out


def take_merges(assign: np.ndarray, pairs: list[DuplicatePair], threshold: float) -> tuple[np.ndarray, list[DuplicatePair]]:
    """The pairs whose log odds exceed `threshold`, best first, each taken unless one of its objects already was:
    the association with them, and the pairs taken."""
    used: set[int] = set()
    taken = []
    assign = assign.copy()
    for q in sorted((q for q in pairs if q.log_odds > threshold), key=lambda q: (-q.log_odds, q.a, q.b)):
        if q.a in used or q.b in used:
            continue
        assign[assign == q.b] = q.a
        used.update((q.a, q.b))
        taken.append(q)
    return assign, taken


def prune_false_positives(assign: np.ndarray, keep: dict[int, bool]) -> np.ndarray:
    """Step 4: measurements of objects that are not kept leave the graph (-1)."""
    return np.array([k if keep.get(int(k), False) else -1 for k in assign], dtype=np.int64)


@timed("moves")
def merge_duplicates(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                     alpha: np.ndarray, cfg: OptimizeConfig, log_p0: float, passes: np.ndarray,
                     blocked: list[DuplicatePair] | None = None) -> tuple[np.ndarray, int]:
    """Join pairs of kept objects of one class whose Bayes factor says they are one (see the module docstring).
    `blocked`, when given, receives the pairs whose Bayes factor says so but that have detections in up to
    `MAX_SHARED` frames in common (an object makes one detection per frame: `joint_merges` tries them with a solve)."""
    pairs = duplicate_pairs(p, sol, assign, keep, ev, alpha, cfg, log_p0, passes, 0 if blocked is None else MAX_SHARED)
    assign, taken = take_merges(assign, [q for q in pairs if not q.shared], cfg.closure_log_odds)
    if blocked is not None:
        blocked.extend(q for q in pairs if q.shared and q.log_odds > cfg.closure_log_odds)
    return assign, len(taken)

"""Step 1 of the method: Dirichlet-process (Chinese restaurant) data association, in numpy.

Poses are fixed; each measurement i is a world point w_i = x_t * o_i with a world covariance
C_i (the measurement noise in the world frame, with the error its look shares: looks.py). An object is the
cluster of its measurements: location = their mean, covariance P_k = the mean's covariance (sum of F) / n^2,
F_i the covariance of i's factor in the graph (C_i without a shared error).
Candidates come from a k-d tree over the measurements' world points and a chi-square gate,
so a sweep costs O(N log N), never O(N K). Where the gate's reach holds most of the log (a bearing log's rays, whose
depth is uncertain: core.bearings), the candidates of every measurement are all live clusters instead (the same
gated set, O(N K) a sweep, without the O(N^2) neighbour lists).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from npslam_cli.core.class_model import log_predictive
from npslam_cli.core.optimize.scores import chi2
from npslam_cli.timing import timed

DENSE_NEIGHBOURS = 1000  # more measurements than this within the gate's reach, on average: candidates are all clusters
_CHUNK = 2000  # measurements scored at once against every cluster (dense): bounds the memory


@dataclass
class AssociationInput:
    """Everything one association step needs (all arrays indexed by measurement)."""

    world: np.ndarray  # (N, d) world points
    cov: np.ndarray  # (N, d, d) world covariances
    labels: np.ndarray  # (N,) int in 1..C
    scores: np.ndarray  # (N,)
    evidence: np.ndarray  # (N, C+1) label counts per detection
    alpha: np.ndarray  # (C+1,) Dirichlet prior
    beta: float  # DP concentration
    log_p0: float  # log base measure density
    gate_chi2: float  # gate probability
    soft: bool = True
    frames: np.ndarray | None = None  # (N,) frame of each measurement: one detection per object per frame
    factor_cov: np.ndarray | None = None  # (N, d, d) F_i for the objects' covariance (None: `cov`)

    @property
    def object_cov(self) -> np.ndarray:
        return self.cov if self.factor_cov is None else self.factor_cov


@dataclass
class AssociationResult:
    assignment: np.ndarray  # (N,) cluster ids, compact 0..K-1 in order of first measurement
    n_changed: int
    sweeps: int


def compact(assign: np.ndarray) -> np.ndarray:
    """Relabel clusters 0..K-1 in order of their first measurement (deterministic ids)."""
    _, first = np.unique(assign, return_index=True)
    order = assign[np.sort(first)]
    remap = {int(c): n for n, c in enumerate(order)}
    return np.array([remap[int(c)] for c in assign], dtype=np.int64)


def n_moved(before: np.ndarray, after: np.ndarray) -> int:
    """Measurements that changed object: all but those kept by a one-to-one matching of old to new
    objects (greedy on the overlap counts), so splits and merges count as moves."""
    if not len(before):
        return 0
    pairs, counts = np.unique(np.column_stack([after, before]), axis=0, return_counts=True)
    used_new: set[int] = set()
    used_old: set[int] = set()
    kept = 0
    for q in np.argsort(-counts, kind="stable"):
        a, b = int(pairs[q, 0]), int(pairs[q, 1])
        if a not in used_new and b not in used_old:
            used_new.add(a)
            used_old.add(b)
            kept += int(counts[q])
    return int(len(before) - kept)


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two assignments group the measurements identically."""
    return bool(np.array_equal(compact(a), compact(b)))


def _unsettled(inp: AssociationInput, assign: np.ndarray, neighbours: list[np.ndarray] | None, new_score: np.ndarray,
               size: np.ndarray, sum_w: np.ndarray, sum_c: np.ndarray, counts: np.ndarray,
               seen: dict[tuple[int, int], int], thresh: float) -> np.ndarray:
    """The detections whose best choice, scored as the first sweep would (without themselves), is not
    their cluster: all at once, so the first sweep visits only those (and the next ones the detections
    next to what changed). The fixed point is the same kind of MAP, not always the same one a full
    first sweep in detection order would reach. `neighbours` None: every live cluster is a candidate (dense)."""
    n, d = inp.world.shape
    if not n:
        return np.zeros(0, dtype=np.int64)
    best = np.full(n, -np.inf)
    stay = np.full(n, -np.inf)
    live = np.flatnonzero(size > 0.5)
    for lo in range(0, n, _CHUNK if neighbours is None else n):
        rows = range(lo, min(lo + _CHUNK, n) if neighbours is None else n)
        ks = [live if neighbours is None else np.unique(assign[neighbours[i]]) for i in rows]
        i_ = np.concatenate([np.full(len(k), i) for i, k in zip(rows, ks, strict=True)])
        k_ = np.concatenate(ks)
        _best_scores(inp, assign, i_, k_, size, sum_w, sum_c, counts, seen, thresh, best, stay)
    # settled: its own cluster is the best choice, or it is alone and a new object is its best choice
    alone = size[assign] < 1.5
    settled = np.where(alone, new_score >= best, (stay >= best) & (stay >= new_score))
    return np.flatnonzero(~settled).astype(np.int64)


def _best_scores(inp: AssociationInput, assign: np.ndarray, i_: np.ndarray, k_: np.ndarray, size: np.ndarray,
                 sum_w: np.ndarray, sum_c: np.ndarray, counts: np.ndarray, seen: dict[tuple[int, int], int],
                 thresh: float, best: np.ndarray, stay: np.ndarray) -> None:
    """`_unsettled`'s scores of the pairs (detection i_, cluster k_) into each detection's best and own-cluster score."""
    d = inp.world.shape[1]
    own = k_ == assign[i_]
    nk = size[k_] - own
    sw = sum_w[k_] - own[:, None] * inp.world[i_]
    sc_ = sum_c[k_] - own[:, None, None] * inp.object_cov[i_]
    cnt = counts[k_] - own[:, None] * inp.evidence[i_]
    valid = nk > 0.5
    if inp.frames is not None:
        valid &= np.array([seen.get((int(k), int(inp.frames[i])), 0) - int(o) == 0
                           for i, k, o in zip(i_.tolist(), k_.tolist(), own.tolist(), strict=True)])
    safe = np.maximum(nk, 1.0)
    S = inp.cov[i_] + sc_ / safe[:, None, None] ** 2
    r = inp.world[i_] - sw / safe[:, None]
    m2 = np.einsum("ki,kij,kj->k", r, np.linalg.inv(S), r)
    total = inp.alpha.sum() + cnt.sum(axis=1)
    lab = inp.labels[i_]
    pred = (inp.alpha[lab] + cnt[np.arange(len(i_)), lab]) / total
    if inp.soft:
        q = inp.scores[i_]
        pred = q * pred + (1.0 - q) * (inp.alpha[0] + cnt[:, 0]) / total
    score = np.log(safe) - 0.5 * (m2 + np.linalg.slogdet(S)[1] + d * np.log(2.0 * np.pi)) + np.log(pred)
    score = np.where(valid & (m2 <= thresh), score, -np.inf)
    np.maximum.at(best, i_, score)
    np.maximum.at(stay, i_[own], score[own])


@timed("association")
def associate(inp: AssociationInput, init: np.ndarray, max_sweeps: int) -> AssociationResult:
    """MAP sweeps of the CRP association from `init` until no assignment changes."""
    n, d = inp.world.shape
    assign = compact(np.asarray(init))
    cap = n + assign.max() + 2 if n else 1
    size = np.zeros(cap)
    sum_w = np.zeros((cap, d))
    sum_c = np.zeros((cap, d, d))
    counts = np.zeros((cap, inp.evidence.shape[1]))
    np.add.at(size, assign, 1.0)
    np.add.at(sum_w, assign, inp.world)
    obj_cov = inp.object_cov
    np.add.at(sum_c, assign, obj_cov)
    np.add.at(counts, assign, inp.evidence)
    free = list(range(cap - 1, assign.max(), -1))  # unused cluster ids, popped from the end
    thresh = chi2.ppf(inp.gate_chi2, d)
    tree = cKDTree(inp.world) if n else None
    eig_c = np.linalg.eigvalsh(inp.cov)[:, -1] if n else np.zeros(0)
    # A member of any gated cluster lies within this radius of w_i (cluster means are inside
    # their members' hull, and a cluster within the gate has a member within 2x the gate).
    radius = 2.0 * np.sqrt(thresh * (eig_c + float(eig_c.max(initial=0.0))))
    log_beta = np.log(inp.beta)
    # An object makes at most one detection per frame: count members per (cluster, frame).
    seen: dict[tuple[int, int], int] = {}
    if inp.frames is not None:
        for j in range(n):
            key = (int(assign[j]), int(inp.frames[j]))
            seen[key] = seen.get(key, 0) + 1
    # the points do not move during the sweeps: neighbours and the "new object" score once (none when dense)
    sample = slice(None, None, max(1, n // 500))  # the mean reach from a sample of the points
    dense = tree is not None and float(np.mean(tree.query_ball_point(inp.world[sample], radius[sample],
                                                                      return_length=True))) > DENSE_NEIGHBOURS
    neighbours = [] if dense or tree is None else [np.asarray(nb, dtype=np.int64)
                                                   for nb in tree.query_ball_point(inp.world, radius)]
    zero = np.zeros((1, counts.shape[1]))
    new_score = np.array([log_beta + inp.log_p0 + float(log_predictive(inp.alpha, zero, int(inp.labels[i]),
                                                                         float(inp.scores[i]), inp.soft)[0]) for i in range(n)])
    total_changed, sweeps = 0, 0
    todo = _unsettled(inp, assign, None if dense else neighbours, new_score, size, sum_w, sum_c, counts, seen, thresh)
    for sweeps in range(1, max_sweeps + 1):  # noqa: B007
        changed = 0
        touched = np.zeros(cap, dtype=bool)  # clusters that gained or lost a member in this sweep
        for i in todo.tolist():
            k_old = assign[i]
            size[k_old] -= 1.0
            sum_w[k_old] -= inp.world[i]
            sum_c[k_old] -= obj_cov[i]
            counts[k_old] -= inp.evidence[i]
            if inp.frames is not None:
                seen[(int(k_old), int(inp.frames[i]))] -= 1
            if size[k_old] < 0.5:
                size[k_old] = 0.0
                sum_w[k_old] = 0.0
                sum_c[k_old] = 0.0
                counts[k_old] = 0.0
            if dense:  # every live cluster; one detection per frame after the gate (the same set)
                cands = np.flatnonzero(size > 0.5)
            else:
                neigh = neighbours[i]
                cands = np.unique(assign[neigh[neigh != i]]) if len(neigh) > 1 else np.zeros(0, np.int64)
                cands = cands[size[cands] > 0.5]
            if inp.frames is not None and len(cands) and not dense:
                f = int(inp.frames[i])
                cands = cands[[seen.get((int(k), f), 0) == 0 for k in cands]]
            best_k, best = -1, float(new_score[i])
            if len(cands):
                nk = size[cands]
                mu = sum_w[cands] / nk[:, None]
                pk = sum_c[cands] / nk[:, None, None] ** 2
                S = inp.cov[i][None] + pk
                r = inp.world[i][None] - mu
                Sinv = np.linalg.inv(S)
                m2 = np.einsum("ki,kij,kj->k", r, Sinv, r)
                ok = m2 <= thresh
                if dense and inp.frames is not None and ok.any():
                    f = int(inp.frames[i])
                    ok[ok] = [seen.get((int(k), f), 0) == 0 for k in cands[ok]]
                if ok.any():
                    _, logdet = np.linalg.slogdet(S)
                    ll = -0.5 * (m2 + logdet + d * np.log(2.0 * np.pi))
                    lp = log_predictive(inp.alpha, counts[cands], int(inp.labels[i]), float(inp.scores[i]), inp.soft)
                    sc = np.where(ok, np.log(nk) + ll + lp, -np.inf)
                    j = int(np.argmax(sc))
                    if sc[j] > best:
                        best_k, best = int(cands[j]), float(sc[j])
            if best_k < 0:
                best_k = k_old if size[k_old] < 0.5 else free.pop()
            if best_k != k_old:
                changed += 1
                touched[k_old] = touched[best_k] = True
                if size[k_old] < 0.5:
                    free.append(int(k_old))
            assign[i] = best_k
            if inp.frames is not None:
                key = (int(best_k), int(inp.frames[i]))
                seen[key] = seen.get(key, 0) + 1
            size[best_k] += 1.0
            sum_w[best_k] += inp.world[i]
            sum_c[best_k] += obj_cov[i]
            counts[best_k] += inp.evidence[i]
        total_changed += changed
        # only a detection next to a cluster that changed can change its mind in the next sweep
        todo = np.arange(n) if dense else np.array([i for i in range(n) if touched[assign[i]]
                                                    or touched[assign[neighbours[i]]].any()], dtype=np.int64)
        if changed == 0 or not len(todo):
            break
    final = compact(assign)
    return AssociationResult(final, total_changed, sweeps)

"""Step 1 of the method: Dirichlet-process (Chinese restaurant) data association, in numpy.

Poses are fixed; each measurement i is a world point w_i = x_t * o_i with a world covariance
C_i (measurement noise, plus the pose marginal when associating by marginalization). An
object is the cluster of its measurements: location = their mean, covariance P_k (gtsam's
marginal when the cluster is unchanged since the solve, else the mean's covariance C/n).
Candidates come from a k-d tree over the measurements' world points and a chi-square gate,
so a sweep costs O(N log N), never O(N K).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import gammaln
from scipy.stats import chi2

from npslam_cli.class_model import log_predictive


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
    object_cov: dict[int, np.ndarray] | None = None  # gtsam marginals of unchanged clusters
    frames: np.ndarray | None = None  # (N,) frame of each measurement: one detection per object per frame


@dataclass
class AssociationResult:
    assignment: np.ndarray  # (N,) cluster ids, compact 0..K-1 in order of first measurement
    n_changed: int
    sweeps: int


def _compact(assign: np.ndarray) -> np.ndarray:
    """Relabel clusters 0..K-1 in order of their first measurement (deterministic ids)."""
    _, first = np.unique(assign, return_index=True)
    order = assign[np.sort(first)]
    remap = {int(c): n for n, c in enumerate(order)}
    return np.array([remap[int(c)] for c in assign], dtype=np.int64)


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two assignments group the measurements identically."""
    return bool(np.array_equal(_compact(a), _compact(b)))


def associate(inp: AssociationInput, init: np.ndarray, max_sweeps: int) -> AssociationResult:
    """MAP sweeps of the CRP association from `init` until no assignment changes."""
    n, d = inp.world.shape
    assign = _compact(np.asarray(init))
    cap = n + assign.max() + 2 if n else 1
    size = np.zeros(cap)
    sum_w = np.zeros((cap, d))
    sum_c = np.zeros((cap, d, d))
    counts = np.zeros((cap, inp.evidence.shape[1]))
    np.add.at(size, assign, 1.0)
    np.add.at(sum_w, assign, inp.world)
    np.add.at(sum_c, assign, inp.cov)
    np.add.at(counts, assign, inp.evidence)
    # gtsam's marginal stays valid for a cluster until its membership changes
    fixed_cov = dict(inp.object_cov or {})
    free = list(range(cap - 1, assign.max(), -1))  # unused cluster ids, popped from the end
    thresh = chi2.ppf(inp.gate_chi2, d)
    tree = cKDTree(inp.world) if n else None
    eig_c = np.linalg.eigvalsh(inp.cov)[:, -1] if n else np.zeros(0)
    big_p = max([np.linalg.eigvalsh(c)[-1] for c in fixed_cov.values()], default=0.0)
    # A member of any gated cluster lies within this radius of w_i (cluster means are inside
    # their members' hull, and a cluster within the gate has a member within 2x the gate).
    radius = 2.0 * np.sqrt(thresh * (eig_c + max(float(eig_c.max(initial=0.0)), big_p)))
    log_beta = np.log(inp.beta)
    # An object makes at most one detection per frame: count members per (cluster, frame).
    seen: dict[tuple[int, int], int] = {}
    if inp.frames is not None:
        for j in range(n):
            key = (int(assign[j]), int(inp.frames[j]))
            seen[key] = seen.get(key, 0) + 1
    total_changed, sweeps = 0, 0
    for sweeps in range(1, max_sweeps + 1):  # noqa: B007
        changed = 0
        for i in range(n):
            k_old = assign[i]
            size[k_old] -= 1.0
            sum_w[k_old] -= inp.world[i]
            sum_c[k_old] -= inp.cov[i]
            counts[k_old] -= inp.evidence[i]
            if inp.frames is not None:
                seen[(int(k_old), int(inp.frames[i]))] -= 1
            if size[k_old] < 0.5:
                size[k_old] = 0.0
                sum_w[k_old] = 0.0
                sum_c[k_old] = 0.0
                counts[k_old] = 0.0
            assert tree is not None
            neigh = tree.query_ball_point(inp.world[i], radius[i])
            cands = np.unique(assign[[j for j in neigh if j != i]]) if len(neigh) > 1 else np.zeros(0, np.int64)
            cands = cands[size[cands] > 0.5]
            if inp.frames is not None and len(cands):
                f = int(inp.frames[i])
                cands = cands[[seen.get((int(k), f), 0) == 0 for k in cands]]
            best_k, best = -1, log_beta + inp.log_p0 + float(
                log_predictive(inp.alpha, np.zeros((1, counts.shape[1])), int(inp.labels[i]), float(inp.scores[i]), inp.soft)[0]
            )
            if len(cands):
                nk = size[cands]
                mu = sum_w[cands] / nk[:, None]
                pk = np.stack([fixed_cov[int(k)] if (int(k) in fixed_cov) else sum_c[k] / nk[j] ** 2
                               for j, k in enumerate(cands)])
                S = inp.cov[i][None] + pk
                r = inp.world[i][None] - mu
                Sinv = np.linalg.inv(S)
                m2 = np.einsum("ki,kij,kj->k", r, Sinv, r)
                ok = m2 <= thresh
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
                fixed_cov.pop(int(k_old), None)
                fixed_cov.pop(int(best_k), None)
                if size[k_old] < 0.5:
                    free.append(int(k_old))
            assign[i] = best_k
            if inp.frames is not None:
                key = (int(best_k), int(inp.frames[i]))
                seen[key] = seen.get(key, 0) + 1
            size[best_k] += 1.0
            sum_w[best_k] += inp.world[i]
            sum_c[best_k] += inp.cov[i]
            counts[best_k] += inp.evidence[i]
        total_changed += changed
        if changed == 0:
            break
    final = _compact(assign)
    return AssociationResult(final, total_changed, sweeps)


def _log_mvbeta(a: np.ndarray) -> np.ndarray:
    return np.asarray(gammaln(a).sum(axis=-1) - gammaln(a.sum(axis=-1)))


def merge_clusters(inp: AssociationInput, assign: np.ndarray) -> tuple[np.ndarray, int]:
    """Merge moves: join two whole clusters when the posterior of the joined partition is higher.

    Single-measurement sweeps cannot move a whole cluster across the gap that drift left between
    two passes over one object; a merge move can. The log ratio of merged over separate is
    CRP: log G(nA+nB) - log G(nA) - log G(nB) - log beta
    class: Dirichlet-multinomial evidence of the joined counts over the separate ones
    position: log N(muA - muB; 0, PA + PB) - log p0 (one location instead of two)
    and a merge also needs the chi-square gate on muA - muB and no frame seen by both clusters.
    Pairs are tried best first; each cluster takes part in at most one merge per call.
    """
    n, d = inp.world.shape
    if n == 0:
        return assign, 0
    assign = _compact(assign)
    K = int(assign.max()) + 1
    size = np.bincount(assign, minlength=K).astype(float)
    mu = np.zeros((K, d))
    np.add.at(mu, assign, inp.world)
    mu /= size[:, None]
    csum = np.zeros((K, d, d))
    np.add.at(csum, assign, inp.cov)
    cov = csum / size[:, None, None] ** 2
    for k, c in (inp.object_cov or {}).items():
        if k < K:
            cov[k] = c
    counts = np.zeros((K, inp.evidence.shape[1]))
    np.add.at(counts, assign, inp.evidence)
    frames: list[set[int]] = [set() for _ in range(K)]
    if inp.frames is not None:
        for j in range(n):
            frames[assign[j]].add(int(inp.frames[j]))
    thresh = chi2.ppf(inp.gate_chi2, d)
    radius = np.sqrt(thresh * 2.0 * float(np.linalg.eigvalsh(cov)[:, -1].max()))
    pairs = cKDTree(mu).query_pairs(radius, output_type="ndarray")
    scored: list[tuple[float, int, int]] = []
    base = _log_mvbeta(inp.alpha[None])[0]
    for a, b in pairs:
        if frames[a] & frames[b]:
            continue
        S = cov[a] + cov[b]
        r = mu[a] - mu[b]
        m2 = float(r @ np.linalg.solve(S, r))
        if m2 > thresh:
            continue
        _, logdet = np.linalg.slogdet(S)
        pos = -0.5 * (m2 + logdet + d * np.log(2.0 * np.pi)) - inp.log_p0
        cls = (_log_mvbeta(inp.alpha + counts[a] + counts[b]) - _log_mvbeta(inp.alpha + counts[a])
               - _log_mvbeta(inp.alpha + counts[b]) + base)
        crp = gammaln(size[a] + size[b]) - gammaln(size[a]) - gammaln(size[b]) - np.log(inp.beta)
        total = float(pos + cls + crp)
        if total > 0 and cls > 0 and pos > 0:
            scored.append((m2, int(a), int(b)))
    used: set[int] = set()
    merged = 0
    target = np.arange(K)
    for _, a, b in sorted(scored):
        if a in used or b in used:
            continue
        used.update((a, b))
        target[b] = a
        merged += 1
    return _compact(target[assign]), merged

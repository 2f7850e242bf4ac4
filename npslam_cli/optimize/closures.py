"""Association level 2: the consistency test for loop closures, in pure numpy.

Re-observing a mapped place is one event, so the tracklets waiting for a decision are matched to
the map jointly. A hypothesis H gives each pending tracklet i an object j or "new". Its score
is the method's posterior over that choice:

    L(H) = sum_{i new} [log beta + log Gamma(m_i) + log p0 + class_new_i]
         + sum_{(i,j) in H} [log Gamma(n_j + m_i) - log Gamma(n_j) + class_join_ij]
         + log  integral  prod_{(i,j) in H} N(r_ij; delta, S_ij)  N(delta; 0, Sigma_delta)  d delta

with r_ij the object's position minus the tracklet's (both in the current estimate), S_ij their
local noise, and delta the one correction shared by every pairing: the drift of this stretch of
trajectory relative to the old map. Its prior Sigma_delta is the pairings' relative covariance
(the joint marginal of pose and object, from the graph). Sharing delta is what rules out a
"shifted by one" hypothesis along a row of identical chairs: shifted, the chairs still pair up,
but the other objects seen in the same window no longer do.

Hypotheses are seeded with delta = 0 and with the delta each single pairing implies (RANSAC's
one-point seed), assigned greedily under that delta, re-centred on the posterior delta and
scored exactly (the integral is Gaussian). A pairing is taken only when every hypothesis within
`log_odds` of the best agrees with it; the rest wait for more evidence.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from npslam_cli.optimize.scores import log_gauss

NEW = -1


@dataclass
class Pending:
    """One tracklet waiting for a decision and its gated candidates."""

    new_score: float  # log beta + log Gamma(m) + log p0 + class_new
    cand: list[int]  # object ids
    prior: np.ndarray  # (c,) CRP + class join terms
    r: np.ndarray  # (c, d) object position - tracklet position
    S: np.ndarray  # (c, d, d) local noise of the pairing
    rel: np.ndarray  # (c, d, d) relative covariance (drift) of the pairing
    frames: frozenset[int] = field(default_factory=frozenset)


@dataclass
class Decision:
    """The best hypothesis, its margin over the runner-up, and which choices are certain."""

    choice: list[int]  # per pending tracklet: object id or NEW
    certain: list[bool]
    margin: float
    n_hypotheses: int


def _score(pend: list[Pending], choice: list[int]) -> tuple[float, np.ndarray]:
    """L(H) and the posterior mean of delta under H."""
    total = 0.0
    rs, Ss, rels = [], [], []
    for t, j in zip(pend, choice, strict=True):
        if j == NEW:
            total += t.new_score
            continue
        c = t.cand.index(j)
        total += float(t.prior[c])
        rs.append(t.r[c])
        Ss.append(t.S[c])
        rels.append(t.rel[c])
    if not rs:
        return total, np.zeros(pend[0].r.shape[1] if pend and len(pend[0].r) else 2)
    r, S = np.array(rs), np.array(Ss)
    D = np.mean(rels, axis=0) + 1e-9 * np.eye(r.shape[1])
    Si = np.linalg.inv(S)
    Lam = np.linalg.inv(D) + Si.sum(axis=0)
    b = np.einsum("nij,nj->i", Si, r)
    mean = np.linalg.solve(Lam, b)
    ll = float(log_gauss(r, S).sum()) + 0.5 * float(b @ mean)
    ll += -0.5 * float(np.linalg.slogdet(D)[1]) - 0.5 * float(np.linalg.slogdet(Lam)[1])
    return total + ll, mean


def _assign(pend: list[Pending], delta: np.ndarray, conflicts: set[tuple[int, int]]) -> list[int]:
    """Each tracklet's best choice given delta, greedily by gain, with no two co-visible tracklets on one object."""
    gains = []
    for i, t in enumerate(pend):
        if not t.cand:
            continue
        g = t.prior + log_gauss(t.r - delta[None], t.S) - t.new_score
        for c in np.argsort(-g):
            if g[c] > 0:
                gains.append((float(g[c]), i, t.cand[int(c)]))
    gains.sort(key=lambda x: (-x[0], x[1], x[2]))
    choice = [NEW] * len(pend)
    taken: dict[int, list[int]] = {}
    for _, i, j in gains:
        if choice[i] != NEW:
            continue
        if any((min(i, o), max(i, o)) in conflicts for o in taken.get(j, [])):
            continue
        choice[i] = j
        taken.setdefault(j, []).append(i)
    return choice


def decide(pend: list[Pending], log_odds: float, conflicts: set[tuple[int, int]] | None = None,
           refine_steps: int = 3) -> Decision:
    """The jointly consistent assignment of the pending tracklets (see the module docstring)."""
    conflicts = conflicts or set()
    d = next((t.r.shape[1] for t in pend if len(t.r)), 2)
    seeds = [np.zeros(d)] + [t.r[c] for t in pend for c in range(len(t.cand))]
    hyps: dict[tuple[int, ...], float] = {tuple([NEW] * len(pend)): _score(pend, [NEW] * len(pend))[0]}
    for delta in seeds:
        for _ in range(refine_steps):
            choice = _assign(pend, delta, conflicts)
            key = tuple(choice)
            if key in hyps:
                break
            hyps[key], delta = _score(pend, choice)
    ranked = sorted(hyps.items(), key=lambda kv: (-kv[1], kv[0]))
    best, top = ranked[0]
    margin = top - ranked[1][1] if len(ranked) > 1 else np.inf
    close = [h for h, s in ranked[1:] if s >= top - log_odds]
    certain = [all(h[i] == best[i] for h in close) for i in range(len(pend))]
    return Decision(list(best), certain, float(margin), len(hyps))

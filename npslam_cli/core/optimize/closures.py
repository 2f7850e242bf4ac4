"""Association level 2: the joint compatibility test for loop closures, in pure numpy.

Re-observing a mapped place is one event, so the tracklets waiting for a decision are matched to
the map jointly (JCBB, Neira & Tardos 2001, scored with the method's posterior). A hypothesis H
gives each pending tracklet i an object j or "new"; its log posterior is

    L(H) = sum_{i new} [log beta + log p0 + class_new_i]
         + sum_{(i,j) in H} [log t_j + class_join_ij]            (CRP over passes, Dirichlet labels)
         + log N(r_H; 0, G_HH + S_H)

with r_H the stacked differences object minus tracklet in the current estimate, G_HH their joint
covariance from the graph (every pairing's pose and object, jointly marginalised: drift shared
by the pairings is counted once) and S_H the pairings' own noise. The joint Gaussian is what
rules out a "shifted by one" hypothesis along a row of identical chairs: shifted, each chair
still pairs up, but the shift the chairs need and the one the other objects in view need differ
by more than their shared drift allows.

Hypotheses are generated like RANSAC's one-point seeds: for delta = 0 and for the offset each
single pairing implies, every tracklet takes its best object under that offset (co-visible
tracklets never share one), re-centred on the pairings' mean offset, and each distinct
assignment is scored exactly. A choice is taken only when every hypothesis within `log_odds`
of the best agrees with it; the others wait for more evidence.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from npslam_cli.core.optimize.scores import log_gauss

NEW = -1
_SEED_SIGMA = 0.15  # spread of a pairing around a seed offset while generating hypotheses (m)


@dataclass
class Pending:
    """One tracklet waiting for a decision and its gated candidates."""

    new_score: float  # log beta + log p0 + class_new
    cand: list[int]  # object ids
    prior: np.ndarray  # (c,) CRP + class join terms
    r: np.ndarray  # (c, d) object position - tracklet position
    S: np.ndarray  # (c, d, d) the pairing's own noise
    rows: np.ndarray  # (c,) block row of each pairing in the group's joint covariance G
    frames: frozenset[int] = field(default_factory=frozenset)
    miss0: float = 0.0  # the negative evidence (a) in new_score, at the current estimate (`negative`)


# negative evidence of a hypothesis (its choice, its offset or None): `negative.Evidence`
EvidenceFn = Callable[[list[int], "np.ndarray | None"], float]


@dataclass
class Decision:
    """The best hypothesis, its margin over the runner-up, and which choices are certain."""

    choice: list[int]  # per pending tracklet: object id or NEW
    certain: list[bool]
    margin: float
    n_hypotheses: int


def score(pend: list[Pending], G: np.ndarray, choice: list[int], evidence: EvidenceFn | None = None) -> float:
    """L(H) of one hypothesis (see the module docstring), with the sensor model's negative evidence if given."""
    total = evidence(choice, _mean_offset(pend, choice)) if evidence is not None else 0.0
    r, rows, S = [], [], []
    for t, j in zip(pend, choice, strict=True):
        if j == NEW:
            total += t.new_score
            continue
        c = t.cand.index(j)
        total += float(t.prior[c])
        r.append(t.r[c])
        rows.append(int(t.rows[c]))
        S.append(t.S[c])
    if not r:
        return total
    d = len(r[0])
    idx = np.concatenate([np.arange(b * d, (b + 1) * d) for b in rows])
    C = G[np.ix_(idx, idx)].copy()
    for n, s in enumerate(S):
        C[n * d:(n + 1) * d, n * d:(n + 1) * d] += s
    return total + float(log_gauss(np.concatenate(r), C))


class _Seeds:
    """Every pairing of the group stacked once, so that assigning under an offset is one vectorised step."""

    def __init__(self, pend: list[Pending]) -> None:
        rows = [(i, c) for i, t in enumerate(pend) for c in range(len(t.cand))]
        self.i = np.array([i for i, _ in rows], dtype=np.int64)
        self.obj = np.array([pend[i].cand[c] for i, c in rows], dtype=np.int64)
        d = next((t.r.shape[1] for t in pend if len(t.r)), 2)
        self.r = np.array([pend[i].r[c] for i, c in rows]).reshape(-1, d)
        spread = np.array([pend[i].S[c] for i, c in rows]).reshape(-1, d, d) + _SEED_SIGMA**2 * np.eye(d)[None]
        self.Si = np.linalg.inv(spread) if len(rows) else spread
        logdet = np.linalg.slogdet(spread)[1] if len(rows) else np.zeros(0)
        prior = np.array([pend[i].prior[c] - pend[i].new_score for i, c in rows])
        self.const = prior - 0.5 * (logdet + d * np.log(2.0 * np.pi)) if len(rows) else np.zeros(0)
        self.n = len(pend)

    def assign(self, delta: np.ndarray, conflicts: set[tuple[int, int]]) -> list[int]:
        """Each tracklet's best choice given an offset, greedily by gain; co-visible tracklets never share an object."""
        e = self.r - delta[None]
        gain = self.const - 0.5 * np.einsum("ni,nij,nj->n", e, self.Si, e)
        choice = [NEW] * self.n
        taken: dict[int, list[int]] = {}
        for q in np.lexsort((self.obj, self.i, -gain)):
            if gain[q] <= 0:
                break
            i, j = int(self.i[q]), int(self.obj[q])
            if choice[i] != NEW or any((min(i, o), max(i, o)) in conflicts for o in taken.get(j, [])):
                continue
            choice[i] = j
            taken.setdefault(j, []).append(i)
        return choice


def _mean_offset(pend: list[Pending], choice: list[int]) -> np.ndarray | None:
    rs = [t.r[t.cand.index(j)] for t, j in zip(pend, choice, strict=True) if j != NEW]
    return np.mean(rs, axis=0) if rs else None


def decide(pend: list[Pending], G: np.ndarray, log_odds: float, conflicts: set[tuple[int, int]] | None = None,
           refine_steps: int = 2, evidence: EvidenceFn | None = None) -> Decision:
    """The jointly compatible assignment of the pending tracklets (see the module docstring)."""
    conflicts = conflicts or set()
    d = next((t.r.shape[1] for t in pend if len(t.r)), 2)
    stack = _Seeds(pend)
    seeds = [np.zeros(d)] + [t.r[c] for t in pend for c in range(len(t.cand))]
    none = tuple([NEW] * len(pend))
    hyps: dict[tuple[int, ...], float] = {none: score(pend, G, list(none), evidence)}
    tried: list[np.ndarray] = []
    for delta in seeds:
        if any(float(np.sum((delta - u) ** 2)) < _SEED_SIGMA**2 for u in tried):
            continue  # an offset this close to one tried already gives the same assignment
        tried.append(delta)
        for _ in range(refine_steps):
            choice = stack.assign(delta, conflicts)
            key = tuple(choice)
            if key not in hyps:
                hyps[key] = score(pend, G, choice, evidence)
            nxt = _mean_offset(pend, choice)
            if nxt is None or np.allclose(nxt, delta):
                break
            delta = nxt
    ranked = sorted(hyps.items(), key=lambda kv: (-kv[1], kv[0]))
    best, top = ranked[0]
    margin = top - ranked[1][1] if len(ranked) > 1 else np.inf
    close = [h for h, s in ranked[1:] if s >= top - log_odds]
    certain = [all(h[i] == best[i] for h in close) for i in range(len(pend))]
    return Decision(list(best), certain, float(margin), len(hyps))

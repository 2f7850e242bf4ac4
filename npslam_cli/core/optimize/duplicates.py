"""Duplicate objects found while the map is built: two objects that the corrected map shows to be
one (a loop closure taken later than it could have been, or a pass that came back from a
detour) are tied together in the graph and their detections pooled.

The test is the one object / two objects log posterior ratio (`scores.merge_log_odds`: Laplace
on their relative position with the covariance of their joint marginal, CRP over passes,
Dirichlet label evidence), taken when it exceeds `closure_log_odds` and the two never share a
frame (an object makes one detection per frame), and only when it is that much better than
merging with any other candidate too: far from where both were seen, several same-class
objects fit, and then none is taken."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from npslam_cli.core.optimize.candidates import MARGIN
from npslam_cli.core.optimize.scores import merge_log_odds

if TYPE_CHECKING:
    from npslam_cli.core.optimize.state import ReplayState


def merge_online(rp: ReplayState, touched: set[int]) -> set[int]:
    """Tie each touched object to a same-class object it is one with; returns the survivors that changed."""
    cfg = rp.cfg
    ix, K = rp.ix, len(rp.objects)
    mapped = ix.alive[:K] & ix.solved[:K] & ix.kept[:K]
    out: set[int] = set()
    used: set[int] = set()
    asks: list[tuple[int, list[int]]] = []
    P = rp.positions() if touched else np.zeros((0, rp.d))
    for a in sorted(touched):
        if not mapped[a]:
            continue
        oa = rp.objects[a]
        # every same-class mapped object within the gate at once (numpy), then the frame test on those left
        ids = np.flatnonzero(mapped & (ix.label[:K] == ix.label[a]))
        ids = ids[ids != a]
        r2 = ((P[ids] - rp.position(a)) ** 2).sum(axis=1)
        bound = np.minimum(2.0 * (ix.bound[a] + ix.bound[ids]),
                           np.asarray(rp.drift.variance(np.full(len(ids), oa.last), ix.last[ids]))) + cfg.local_sigma**2
        gate = r2 <= (np.sqrt(rp.thresh * bound) + MARGIN) ** 2  # on the positions as last read, then exact
        near: list[tuple[float, int]] = []
        for b, bk in zip(ids[gate].tolist(), bound[gate].tolist(), strict=True):
            r = rp.position(a) - rp.position(b)
            q = float(r @ r)
            if q > rp.thresh * bk or oa.frames & rp.objects[b].frames:
                continue
            near.append((q / bk, b))
        # the two nearest (in their bound's units) are the partner and its rival: enough to see if one is clearly it
        asks.append((a, [b for _, b in sorted(near)[:2]]))
    # one joint marginal for every pair asked (ISAM2's Bayes tree walked once, not once per pair)
    keys = sorted({k for a, bs in asks if bs for k in (a, *bs)})
    J = rp.g.joint_covariance([], keys) if keys else np.zeros((0, 0))
    col = {k: n * rp.d for n, k in enumerate(keys)}
    d = rp.d
    for a, bs in asks:
        if a in used or any(b in used for b in bs):  # a partner or rival merged this round: a's turn comes again
            continue
        oa = rp.objects[a]
        scored: list[tuple[float, int]] = []
        for b in bs:
            ob = rp.objects[b]
            r = rp.position(a) - rp.position(b)
            ia, ib = col[a], col[b]
            S = (J[ia:ia + d, ia:ia + d] + J[ib:ib + d, ib:ib + d] - J[ia:ia + d, ib:ib + d] - J[ib:ib + d, ia:ia + d]
                 + cfg.local_sigma**2 * np.eye(d))
            lo = merge_log_odds(r, S, oa.n_tracklets, ob.n_tracklets, oa.counts, ob.counts, rp.alpha,  # type: ignore[arg-type]
                                cfg.dp_concentration, rp.log_p0)
            scored.append((lo, b))
        scored.sort(reverse=True)
        # as for a loop closure: taken only when clearly better than keeping them apart and than any other partner
        runner_up = max(0.0, scored[1][0]) if len(scored) > 1 else 0.0
        if scored and scored[0][0] - runner_up > cfg.closure_log_odds:
            best_k = scored[0][1]
            keep, gone = min(a, best_k), max(a, best_k)
            rp.absorb(keep, gone)
            used.update((a, best_k))
            out.add(keep)
    return out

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

from npslam_cli.class_model import class_posterior
from npslam_cli.optimize.scores import merge_log_odds

if TYPE_CHECKING:
    from npslam_cli.optimize.incremental import _Replay


def _label(rp: _Replay, k: int) -> int:
    return int(np.argmax(class_posterior(rp.alpha, rp.objects[k].counts)[0][1:]))  # type: ignore[arg-type]


def merge_online(rp: _Replay, touched: set[int]) -> set[int]:
    """Tie each touched object to a same-class object it is one with; returns the survivors that changed."""
    cfg = rp.cfg
    mapped = [k for k, o in enumerate(rp.objects) if rp.alive(k) and rp.solved(k) and rp.kept(o)]
    labels = {k: _label(rp, k) for k in mapped}
    out: set[int] = set()
    used: set[int] = set()
    for a in sorted(touched):
        if a not in labels or a in used:
            continue
        oa = rp.objects[a]
        near: list[tuple[float, int]] = []
        for b in mapped:
            ob = rp.objects[b]
            if b == a or b in used or labels[b] != labels[a] or oa.frames & ob.frames:
                continue
            r = rp.position(a) - rp.position(b)
            bound = min(2.0 * (oa.bound + ob.bound), float(rp.drift.variance(oa.last, ob.last))) + cfg.local_sigma**2
            if float(r @ r) <= rp.thresh * bound:
                near.append((float(r @ r) / bound, b))
        # the two nearest (in their bound's units) are the partner and its rival: enough to see if one is clearly it
        scored: list[tuple[float, int]] = []
        for _, b in sorted(near)[:2]:
            ob = rp.objects[b]
            r = rp.position(a) - rp.position(b)
            J = rp.g.joint_covariance([], [a, b])
            d = rp.d
            S = J[:d, :d] + J[d:, d:] - J[:d, d:] - J[d:, :d] + cfg.local_sigma**2 * np.eye(d)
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

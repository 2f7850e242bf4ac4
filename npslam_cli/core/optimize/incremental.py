"""Association level 2 driver: tracklets to objects in time order, on an incrementally solved graph.

The log is replayed a chunk of frames at a time. Each chunk's poses enter gtsam's ISAM2
initialised from the solved pose before them, so the estimate is always the MAP of what has
been seen. A tracklet is decided once it is complete (or long enough) and its poses are solved,
against the objects mapped so far: candidates are gated and tested with the *relative*
covariance of the tracklet's pose and each object (their joint marginal from ISAM2's Bayes
tree), which stays small for objects seen recently and grows only across a loop. Every
tracklet waiting for a decision is tested jointly (`closures.decide`); a choice is committed
only when no close alternative disagrees with it, and its measurements go into the graph at
once, so the next decisions see the corrected map. Two objects that the corrected map shows to
be one (`duplicates.merge_online`) are tied together. A tracklet still undecided after
`max_defer` frames becomes an object of its own: a missed loop closure costs far less than a
wrong one.
"""

from __future__ import annotations

import numpy as np

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.geometry import from_matrices
from npslam_cli.core.optimize.duplicates import merge_online
from npslam_cli.core.optimize.problem import Problem
from npslam_cli.core.optimize.replay import READY, IncrementalResult, _Replay
from npslam_cli.core.optimize.tracklets import Tracklets
from npslam_cli.progress import Progress
from npslam_cli.timing import timed


@timed("association")
def associate_incremental(p: Problem, poses0: np.ndarray, tr: Tracklets, ev: np.ndarray, alpha: np.ndarray,
                          cfg: OptimizeConfig, log_p0: float, progress: Progress | None = None) -> IncrementalResult:
    """Tracklets to objects in time order on an ISAM2 graph (see the module docstring)."""
    rp = _Replay(p, poses0, tr, ev, alpha, cfg, log_p0)
    n_frames = len(p.odometry)
    first = np.array([int(p.frame_index[m[0]]) for m in tr.members], dtype=np.int64)
    by_start = np.argsort(first, kind="stable")
    frames_of = [p.frame_index[m] for m in tr.members]
    starts = list(range(1, n_frames, cfg.chunk_frames)) + [n_frames]  # the last step only decides
    live: list[int] = []  # tracklets started and not yet wholly committed
    nxt = 0
    rp.update()
    for c, t0 in enumerate(starts):
        final = t0 >= n_frames
        t1 = n_frames if final else min(t0 + cfg.chunk_frames, n_frames)
        if progress and c % 20 == 0:
            progress("associate", c, len(starts))
        rp.now = t0
        if not final:
            rp.add_poses(t0, t1)
        while nxt < len(by_start) and first[by_start[nxt]] < t1:
            live.append(int(by_start[nxt]))
            nxt += 1
        touched: set[int] = set()
        for t in live:  # detections of decided tracklets follow their object (their poses may be buffered)
            upto = int(np.searchsorted(frames_of[t], t1))
            if rp.tr_obj[t] >= 0 and upto > rp.done[t]:
                touched.add(rp.commit(t, int(rp.tr_obj[t]), upto))
        # decisions need solved poses: members before t0 (all of them on the final step)
        ready = []
        for t in live if final or c % cfg.decide_every == 0 else ():
            upto = int(np.searchsorted(frames_of[t], t0))
            if rp.tr_obj[t] < 0 and upto > 0 and (upto == len(tr.members[t]) or upto >= READY):
                ready.append((t, upto))
        closures = 0
        new: set[int] = set()
        if ready:
            new, closures = rp.decide_ready(ready, t0, final)
            touched |= new
        rp.update(cfg.isam_extra_steps if closures else 0)
        rp.refresh(touched)
        # duplicates: the objects given a new pass (the refinement tests every pair again on the whole map)
        suspects = new
        if suspects:
            merged = merge_online(rp, suspects)
            if merged:
                rp.update()
                rp.refresh(merged)
        live = [t for t in live if rp.done[t] < len(tr.members[t])]
    assign = np.full(len(p.det), -1, dtype=np.int64)
    for k, o in enumerate(rp.objects):
        if o.members:
            assign[o.members] = k
    rp.g.solve_all()
    poses = from_matrices(rp.g.pose_matrices())
    locs = rp.g.object_positions([k for k, o in enumerate(rp.objects) if o.in_graph and o.members])
    return IncrementalResult(assign, poses, locs, rp.closures, rp.deferred_new, rp.merged)

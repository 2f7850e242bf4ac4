"""Association level 2 driver: tracklets to objects in time order, on an incrementally solved graph.

The log is replayed a chunk of frames at a time. Each chunk's poses enter gtsam's ISAM2
initialised from the solved pose before them, so the estimate is always the MAP of what has
been seen. A tracklet is decided once it is complete (or long enough), against the objects
mapped so far: candidates are gated with the *relative* covariance of the tracklet's pose and
the object (their joint marginal from ISAM2's Bayes tree), which stays small for objects seen
recently and grows only across a loop. Every tracklet waiting for a decision is tested jointly
(`closures.decide`); a choice is committed only when no close alternative disagrees with it,
and its measurements go into the graph at once, so the next decisions see the corrected map.
A tracklet still undecided after `max_defer` frames becomes an object of its own: a missed loop
closure costs far less than a wrong one, and the batch refinement can still merge it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from npslam_cli.class_model import class_posterior
from npslam_cli.config import OptimizeConfig
from npslam_cli.geometry import from_matrices, sensor_to_world, to_matrices
from npslam_cli.graph import IncrementalGraph, L
from npslam_cli.optimize.candidates import group, look
from npslam_cli.optimize.closures import NEW, decide
from npslam_cli.optimize.problem import Problem, Progress
from npslam_cli.optimize.scores import Drift
from npslam_cli.optimize.tracklets import Tracklets

READY = 8  # a tracklet this long is decided before it ends (its later detections follow it)
SEARCH_GATE = 1.0 - 1e-9  # candidates: the gate bounds the search; the joint posterior decides


@dataclass
class MapObject:
    members: list[int] = field(default_factory=list)
    counts: np.ndarray | None = None
    frames: set[int] = field(default_factory=set)
    in_graph: bool = False
    n_tracklets: int = 0
    last: int = 0
    bound: float = 0.0  # largest eigenvalue of its absolute marginal when last refreshed (an upper bound)


@dataclass
class IncrementalResult:
    assign: np.ndarray  # object of each detection
    keep: dict[int, bool]
    poses: np.ndarray
    locations: dict[int, np.ndarray]
    n_closures: int
    n_deferred_new: int


class _Replay:
    """The state of the time-ordered pass (graph, objects, tracklets' progress)."""

    def __init__(self, p: Problem, poses0: np.ndarray, tr: Tracklets, ev: np.ndarray, alpha: np.ndarray,
                 cfg: OptimizeConfig, log_p0: float) -> None:
        self.p, self.tr, self.ev, self.alpha, self.cfg, self.log_p0 = p, tr, ev, alpha, cfg, log_p0
        self.d = p.dim
        self.g = IncrementalGraph(p.planar)
        self.rel = np.linalg.inv(to_matrices(p.odometry)[:-1]) @ to_matrices(p.odometry)[1:]
        self.drift = Drift(poses0[:, : self.d], p.sigma_xy, p.sigma_theta)
        self.objects: list[MapObject] = []
        self.tr_obj = np.full(len(tr), -1, dtype=np.int64)
        self.done = np.zeros(len(tr), dtype=np.int64)  # members already committed
        self.thresh = chi2.ppf(SEARCH_GATE, self.d)
        self.closures = 0
        self.deferred_new = 0
        self.g.add_pose(0, p.odometry[0])
        self.g.add_prior(0, p.odometry[0], p.prior_sigma)

    # -- the graph ------------------------------------------------------------------------------
    def add_poses(self, t0: int, t1: int) -> None:
        T = self.T[t0 - 1]
        rows = []
        for t in range(t0, t1):
            T = T @ self.rel[t - 1]
            rows.append(T.copy())
        for t, row in zip(range(t0, t1), from_matrices(np.stack(rows)), strict=True):
            self.g.add_pose(t, row)
            self.g.add_odometry(t - 1, t, self.p.odometry[t - 1], self.p.odometry[t], self.p.sigma_xy, self.p.sigma_theta)

    def update(self, extra_steps: int = 0) -> None:
        """Solve the buffered chunk (ISAM2) and cache every pose of the estimate."""
        self.g.update(extra_steps)
        self.T = self.g.pose_matrices()
        self._pos: dict[int, np.ndarray] = {}

    def world(self, dets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points and covariances of detections under the current estimate."""
        T = self.T[self.p.frame_index[dets]]
        w = sensor_to_world(T, self.p.offset[dets])[:, : self.d]
        R = T[:, : self.d, : self.d]
        c = R @ self.p.cov[dets][:, : self.d, : self.d] @ np.transpose(R, (0, 2, 1))
        return w, c

    def kept(self, o: MapObject) -> bool:
        assert o.counts is not None
        post = class_posterior(self.alpha, o.counts)[0]
        return bool(post[0] <= self.cfg.tau and len(o.members) >= self.cfg.min_measurements)

    def _factors(self, k: int, dets: list[int]) -> None:
        for i in dets:
            self.g.add_measurement(int(self.p.frame_index[i]), k, self.p.offset[i], self.p.cov[i])

    def commit(self, t: int, k: int, upto: int) -> None:
        """Give tracklet t's members done..upto to object k (NEW: a new object)."""
        dets = self.tr.members[t][self.done[t]:upto].tolist()
        if not dets:
            return
        if k == NEW:
            k = len(self.objects)
            self.objects.append(MapObject(counts=np.zeros(self.ev.shape[1])))
        o = self.objects[k]
        o.n_tracklets += int(self.done[t] == 0)
        self.tr_obj[t] = k
        self.done[t] = upto
        o.members += dets
        assert o.counts is not None
        o.counts = o.counts + self.ev[dets].sum(axis=0)
        o.frames.update(self.p.frame_index[dets].tolist())
        o.last = max(o.last, int(self.p.frame_index[dets].max()))
        if o.in_graph:
            self._factors(k, dets)
        elif self.kept(o):
            w, _ = self.world(np.array(o.members))
            loc = np.zeros(3)
            loc[: self.d] = w.mean(axis=0)
            self.g.add_object(k, loc)
            self._factors(k, o.members)
            o.in_graph = True

    # -- what the candidates need -------------------------------------------------------------
    def position(self, k: int) -> np.ndarray:
        """Object k's position now: solved, or the mean of its detections for an object outside the graph."""
        if k not in self._pos:
            o = self.objects[k]
            if self.solved(k):
                self._pos[k] = self.g.object_positions([k])[k][: self.d]
            else:
                self._pos[k] = self.world(np.array(o.members))[0].mean(axis=0)
        return self._pos[k]

    def solved(self, k: int) -> bool:
        """Object k has a variable in the solved graph (not only in the buffer of the next update)."""
        return self.objects[k].in_graph and bool(self.g.estimate.exists(L(k)))

    def loose_variance(self, k: int, rf: int) -> float:
        """Isotropic variance of an object outside the graph relative to pose rf: the drift since it was seen."""
        o = self.objects[k]
        return float(self.drift.variance(o.last, rf)) + self.p.cov[o.members[0]][0, 0] / len(o.members)

    # -- the pass -------------------------------------------------------------------------------
    def refresh(self, touched: set[int]) -> None:
        for k in touched:
            if self.objects[k].in_graph:
                self.objects[k].bound = float(np.linalg.eigvalsh(self.g.isam.marginalCovariance(L(k)))[-1])

    def decide_ready(self, ready: list[tuple[int, int]], now: int, final: bool) -> set[int]:
        """Decide the ready tracklets (tracklet, known members) jointly; returns the objects touched."""
        looks = [look(self, t, upto) for t, upto in ready]
        touched: set[int] = set()
        # Likely false positives and tracklets with nowhere to go are decided on their own, at once:
        # they never enter the graph, so they take no part in a loop closure.
        alone = [lk for lk in looks if not lk.cand or lk.false_alone]
        joint = [lk for lk in looks if lk.cand and not lk.false_alone]
        for lk in alone:
            k = NEW
            if lk.cand:
                pend, G = group(self, [lk])
                k = decide(pend, G, 0.0).choice[0]
            self.commit(lk.t, k, lk.upto)
            touched.add(int(self.tr_obj[lk.t]))
        if not joint:
            return touched
        pend, G = group(self, joint)
        conflicts = {(a, b) for a in range(len(pend)) for b in range(a + 1, len(pend)) if pend[a].frames & pend[b].frames}
        dec = decide(pend, G, self.cfg.closure_log_odds, conflicts)
        for n, lk in enumerate(joint):
            if dec.certain[n] or not pend[n].cand:
                k = dec.choice[n]
                self.closures += k != NEW
            elif final or now - lk.rf > self.cfg.max_defer:
                self.deferred_new += 1
                k = NEW
            else:
                continue
            self.commit(lk.t, k, lk.upto)
            touched.add(int(self.tr_obj[lk.t]))
        return touched


def associate_incremental(p: Problem, poses0: np.ndarray, tr: Tracklets, ev: np.ndarray, alpha: np.ndarray,
                          cfg: OptimizeConfig, log_p0: float, progress: Progress | None = None) -> IncrementalResult:
    """Tracklets to objects in time order on an ISAM2 graph (see the module docstring)."""
    rp = _Replay(p, poses0, tr, ev, alpha, cfg, log_p0)
    n_frames = len(p.odometry)
    first = np.array([int(p.frame_index[m[0]]) for m in tr.members], dtype=np.int64)
    by_start = np.argsort(first, kind="stable")
    frames_of = [p.frame_index[m] for m in tr.members]
    chunk = cfg.chunk_frames
    starts = list(range(1, max(n_frames, 2), chunk))
    live: list[int] = []  # tracklets started and not yet wholly committed
    nxt = 0
    rp.update()
    for c, t0 in enumerate(starts):
        t1 = min(t0 + chunk, n_frames)
        if progress and c % 20 == 0:
            progress("associate", c, len(starts))
        rp.add_poses(t0, t1)
        rp.update()
        final = t1 >= n_frames
        horizon = n_frames if final else t1
        while nxt < len(by_start) and first[by_start[nxt]] < horizon:
            live.append(int(by_start[nxt]))
            nxt += 1
        known = {t: int(np.searchsorted(frames_of[t], horizon)) for t in live}
        touched: set[int] = set()
        for t, upto in known.items():  # detections of decided tracklets follow their object
            if rp.tr_obj[t] >= 0 and upto > rp.done[t]:
                rp.commit(t, int(rp.tr_obj[t]), upto)
                touched.add(int(rp.tr_obj[t]))
        ready = [(t, upto) for t, upto in known.items() if rp.tr_obj[t] < 0
                 and (upto == len(tr.members[t]) or upto >= READY)]
        if ready:
            touched |= rp.decide_ready(ready, t1, final)
        if touched:
            rp.update(cfg.isam_extra_steps)
        rp.refresh(touched)
        live = [t for t in live if rp.done[t] < len(tr.members[t])]
        if final:
            break
    assign = np.full(len(p.det), -1, dtype=np.int64)
    keep: dict[int, bool] = {}
    for k, o in enumerate(rp.objects):
        assign[o.members] = k
        keep[k] = o.in_graph and rp.kept(o)
    poses = from_matrices(rp.T)
    locs = rp.g.object_positions([k for k, o in enumerate(rp.objects) if o.in_graph])
    return IncrementalResult(assign, keep, poses, locs, rp.closures, rp.deferred_new)

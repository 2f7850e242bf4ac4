"""The state of association level 2 (see `incremental`): the ISAM2 graph, the map's objects and each
tracklet's progress, with what the candidate test (`candidates`), the joint decision
(`closures`) and the duplicate test (`duplicates`) need from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.class_model import class_posterior
from npslam_cli.core.geometry import from_matrices, sensor_to_world, to_matrices
from npslam_cli.core.graph import IncrementalGraph
from npslam_cli.core.optimize.candidates import group, look
from npslam_cli.core.optimize.closures import NEW, decide
from npslam_cli.core.optimize.negative import Evidence
from npslam_cli.core.optimize.object_index import ObjectIndex
from npslam_cli.core.optimize.problem import Problem
from npslam_cli.core.optimize.scores import Drift, chi2
from npslam_cli.core.optimize.state import MapObject
from npslam_cli.core.optimize.tracklets import Tracklets
from npslam_cli.core.optimize.view import PoseSketch, View

RECENT = 500  # frames: solved objects seen this recently are read again after every update (positions)
FULL_REFRESH = 25  # updates: every object's position is read again this often
READY = 8  # a tracklet this long is decided before it ends (its later detections follow it)
SEARCH_GATE = 1.0 - 1e-9  # candidates: the gate bounds the search; the joint posterior decides


@dataclass
class IncrementalResult:
    assign: np.ndarray  # object of each detection
    poses: np.ndarray
    locations: dict[int, np.ndarray]
    n_closures: int
    n_deferred_new: int
    n_merged: int


class _Replay:
    """The state of the time-ordered pass (graph, objects, tracklets' progress)."""

    def __init__(self, p: Problem, poses0: np.ndarray, tr: Tracklets, ev: np.ndarray, alpha: np.ndarray,
                 cfg: OptimizeConfig, log_p0: float) -> None:
        self.p, self.tr, self.ev, self.alpha, self.cfg, self.log_p0 = p, tr, ev, alpha, cfg, log_p0
        self.d = p.dim
        self.g = IncrementalGraph(p.planar)
        self.g.rows_of = lambda k: np.array(self.objects[k].members, dtype=np.int64)
        self.rel = np.linalg.inv(to_matrices(p.odometry)[:-1]) @ to_matrices(p.odometry)[1:]
        self.drift = Drift(poses0[:, : self.d], p.sigma_xy, p.sigma_theta)
        self.objects: list[MapObject] = []
        self.tr_obj = np.full(len(tr), -1, dtype=np.int64)
        self.done = np.zeros(len(tr), dtype=np.int64)  # members already committed
        self.thresh = chi2.ppf(SEARCH_GATE, self.d)
        self.gate = chi2.ppf(cfg.gate_chi2, self.d)
        self.closures = self.deferred_new = self.merged = 0
        self._T: dict[int, np.ndarray] = {}
        self._view: View | None = None  # for the negative evidence
        self._sketch = PoseSketch(p)
        # negative evidence needs a planar sensor model (range, field of view, detection chance)
        self.negative = bool(p.planar and p.p_detect is not None and p.sensor_range and p.sensor_fov)
        self._pos: dict[int, np.ndarray] = {}
        self.ready_since: dict[int, int] = {}  # tracklet -> the frame its decision was first asked for
        self.ix = ObjectIndex(self.d, ev.shape[1])
        self.now = 0  # the first frame not yet solved
        self._unsolved_in_graph: set[int] = set()  # objects added to the graph since the last update
        self.g.add_pose(0, p.odometry[0])
        self.g.add_prior(0, p.odometry[0], p.prior_sigma)

    # -- the graph ------------------------------------------------------------------------------
    def add_poses(self, t0: int, t1: int) -> None:
        T = self.pose_matrices(np.array([t0 - 1]))[0]
        rows = []
        for t in range(t0, t1):
            T = T @ self.rel[t - 1]
            rows.append(T.copy())
        for t, row in zip(range(t0, t1), from_matrices(np.stack(rows)), strict=True):
            self.g.add_pose(t, row)
            self.g.add_odometry(t - 1, t, self.p.odometry[t - 1], self.p.odometry[t], self.p.sigma_xy, self.p.sigma_theta,
                                self.p.odometry_step(t))

    def update(self, extra_steps: int = 0) -> None:
        """Solve the buffered chunk (ISAM2); cached poses and positions are read again when asked."""
        self.g.update(extra_steps)
        self._T, self._pos = {}, {}
        self._view = None
        self._sketch.updates += 1
        for k in self._unsolved_in_graph:
            self.ix.solved[k] = True
        self._unsolved_in_graph = set()
        self.ix.fresh = False
        self.ix.updates_since_full += 1

    def pose_matrices(self, frames: np.ndarray) -> np.ndarray:
        for f in set(frames.tolist()) - self._T.keys():
            self._T[f] = self.g.pose_matrix(f)
        return np.stack([self._T[f] for f in frames.tolist()])

    def view(self) -> View:
        """Solved poses and detections for the negative evidence (`negative`), read once per update."""
        if self._view is None:
            self._view = View(self, self._sketch)
        return self._view

    def world(self, dets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points and covariances of detections under the current estimate."""
        T = self.pose_matrices(self.p.frame_index[dets])
        w = sensor_to_world(T, self.p.offset[dets])[:, : self.d]
        R = T[:, : self.d, : self.d]
        c = R @ self.p.cov[dets][:, : self.d, : self.d] @ np.transpose(R, (0, 2, 1))
        return w, c

    def kept(self, o: MapObject) -> bool:
        assert o.counts is not None
        post = class_posterior(self.alpha, o.counts)[0]
        return bool(post[0] <= self.cfg.tau and len(o.members) >= self.cfg.min_measurements)

    def _index(self, k: int) -> None:
        """Mirror object k into the index arrays (after its members, labels or graph state changed)."""
        o, ix = self.objects[k], self.ix
        assert o.counts is not None
        ix.grow(k + 1)
        ix.counts[k] = o.counts
        ix.n_members[k] = len(o.members)
        ix.n_tracklets[k] = o.n_tracklets
        ix.last[k] = o.last
        ix.alive[k] = o.merged_into < 0 and bool(o.members)
        ix.kept[k] = bool(o.members) and self.kept(o)
        ix.label[k] = int(np.argmax(class_posterior(self.alpha, o.counts)[0][1:]))
        ix.local_var[k] = self.local_variance(k) if o.members else 0.0
        ix.bound[k] = o.bound
        if o.members and not ix.solved[k]:
            ix.pos[k] = self.position(k)  # the anchor of an object outside the solved graph

    def _factors(self, k: int, dets: list[int]) -> None:
        for i in dets:
            self.g.add_measurement(int(self.p.frame_index[i]), k, self.p.offset[i], self.p.factor_cov(i),
                                   model=self.p.measurement_model(i))

    def commit(self, t: int, k: int, upto: int) -> int:
        """Give tracklet t's members done..upto to object k (NEW: a new object); returns the object."""
        dets = self.tr.members[t][self.done[t]:upto].tolist()
        if k == NEW:
            k = len(self.objects)
            self.objects.append(MapObject(counts=np.zeros(self.ev.shape[1])))
        o = self.objects[k]
        self._pos.pop(k, None)
        o.n_tracklets += int(self.done[t] == 0)
        self.tr_obj[t] = k
        self.done[t] = upto
        if not dets:
            self._index(k)
            return k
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
            self._unsolved_in_graph.add(k)
        self._index(k)
        return k

    def absorb(self, a: int, b: int) -> None:
        """Object b is object a: its detections, labels and passes move to a, and the graph ties them."""
        oa, ob = self.objects[a], self.objects[b]
        assert oa.counts is not None and ob.counts is not None
        self._sketch.moved(float(np.linalg.norm(self.position(a) - self.position(b))))
        self._pos.pop(a, None)
        self._pos.pop(b, None)
        oa.members += ob.members
        oa.counts = oa.counts + ob.counts
        oa.frames |= ob.frames
        oa.n_tracklets += ob.n_tracklets
        oa.last = max(oa.last, ob.last)
        self.tr_obj[self.tr_obj == b] = a
        ob.members, ob.frames, ob.merged_into = [], set(), a
        self.g.add_tie(a, b)
        self.merged += 1
        self._index(a)
        self._index(b)

    # -- what the candidates need -------------------------------------------------------------
    def solved(self, k: int) -> bool:
        """Object k has a variable in the solved graph (not only in the buffer of the next update)."""
        return self.objects[k].in_graph and self.g.is_solved(k)

    def alive(self, k: int) -> bool:
        return self.objects[k].merged_into < 0

    def position(self, k: int) -> np.ndarray:
        """Object k's position now: solved, or the mean of its detections for an object outside the graph."""
        if k not in self._pos:
            if self.solved(k):
                self._pos[k] = self.g.object_position(k)
            else:
                self._pos[k] = self.world(np.array(self.objects[k].members))[0].mean(axis=0)
                if k < len(self.ix.pos):
                    self.ix.pos[k] = self._pos[k]
        return self._pos[k]

    def positions(self) -> np.ndarray:
        """(K, d) positions of every object for the prefilters (candidates.MARGIN allows for their staleness):
        after an update the solved objects seen in the last RECENT frames are read again (new data moves
        them most), all of them every FULL_REFRESH updates; the others keep where they were last looked at.
        Reading every object after every update would cost O(K) gtsam reads per chunk."""
        ix, K = self.ix, len(self.objects)
        if not ix.fresh:
            full = ix.updates_since_full >= FULL_REFRESH
            pick = ix.solved[:K] & ix.alive[:K] & (full | (ix.last[:K] >= self.now - RECENT))
            for k in np.flatnonzero(pick).tolist():
                ix.pos[k] = self.position(k)
            ix.fresh = True
            if full:
                ix.updates_since_full = 0
        return ix.pos[:K]

    def drift_variance(self, k: int, rf: int) -> float:
        """Isotropic variance of object k relative to pose rf from the odometry drift since it was seen (an upper bound)."""
        o = self.objects[k]
        return float(self.drift.variance(o.last, rf)) + self.local_variance(k)

    def local_variance(self, k: int) -> float:
        """The noise of object k's mean position alone: what an object outside the graph is matched with. It is not
        in the map, so it may not close a loop: a tracklet joins it only where it fits the estimate as it is."""
        o = self.objects[k]
        shared = 0.0 if self.p.shared_cov is None else float(self.p.shared_cov[o.members[0]][0, 0])
        return float(self.p.cov[o.members[0]][0, 0]) / len(o.members) + shared

    def shared(self, dets: np.ndarray) -> np.ndarray | None:
        """The world covariance of the error the look of `dets` shares (the mean over them; None: no such error)."""
        if self.p.shared_cov is None:
            return None
        R = self.pose_matrices(self.p.frame_index[dets])[:, : self.d, : self.d]
        return np.asarray((R @ self.p.shared_cov[dets][:, : self.d, : self.d] @ np.transpose(R, (0, 2, 1))).mean(axis=0))

    def refresh(self, touched: set[int]) -> None:
        for k in touched:
            if self.solved(k) and self.alive(k):
                self.objects[k].bound = float(np.linalg.eigvalsh(self.g.marginal("l", k))[-1])
                self.ix.bound[k] = self.objects[k].bound

    # -- decisions ------------------------------------------------------------------------------
    def decide_ready(self, ready: list[tuple[int, int]], now: int, final: bool) -> tuple[set[int], int]:
        """Decide the ready tracklets (tracklet, known members) jointly; the objects touched, closures made."""
        looks = [look(self, t, upto) for t, upto in ready]
        touched: set[int] = set()
        closures = 0
        joint = [lk for lk in looks if (lk.cand or lk.pruned) and not lk.false_alone]
        if joint:
            pend, G = group(self, joint)
            conflicts = {(a, b) for a in range(len(pend)) for b in range(a + 1, len(pend)) if pend[a].frames & pend[b].frames}
            evidence = Evidence(self, joint, pend) if self.negative else None
            dec = decide(pend, G, self.cfg.closure_log_odds, conflicts, evidence=evidence)
            for n, lk in enumerate(joint):
                k = dec.choice[n]
                if dec.certain[n] or not pend[n].cand:
                    if k != NEW:  # a loop closure: its gap (the object now against the look) may move the map
                        closures += 1
                        self._sketch.moved(float(np.linalg.norm(self.position(k) - lk.wm)))
                elif final or now - self.ready_since.setdefault(lk.t, now) > self.cfg.max_defer:
                    self.deferred_new += 1
                    k = NEW
                else:
                    continue
                touched.add(self.commit(lk.t, k, lk.upto))
        # Then likely false positives and tracklets with nowhere to go, each on its own, at once. A likely false
        # positive never closes a loop: it joins an object only where it fits the map as it is, and never one
        # that this round already gave a detection in one of its frames.
        for lk in looks:
            if not (lk.cand or lk.pruned) or lk.false_alone:
                k = NEW
                if lk.cand:
                    pend1, G1 = group(self, [lk], self.gate, local_only=True)
                    k = decide(pend1, G1, 0.0).choice[0] if pend1[0].cand else NEW
                if k != NEW and self.objects[k].frames & lk.frames:
                    k = NEW
                touched.add(self.commit(lk.t, k, lk.upto))
        self.closures += closures
        return touched, closures

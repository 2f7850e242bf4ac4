"""Baseline `mu2016`: the association rules of the authors' published code (BeipengMu/objectSLAM,
`Processer.m`, `DPsample` and `optimize`), as docs/method.md "The published code's rules" states them.

- Start frame by frame: dead-reckoned poses, one object per detection, each holding a count
  vector over the C labels.
- Each round: sweep the detections from the last to the first. Take detection k out of its
  object (its label's count goes down; an object whose counts reach zero disappears), place it
  in the world with the current pose of its frame, score every object j by
  `exp(-4 d_kj^2) * count_j(label_k)` (d_kj to j's position from the last solve, or, for an
  object created during this sweep, to the world position of the detection that created it)
  and join the best if its score exceeds `DP_alpha`, else start a new object there.
- Then one batch solve: a prior on x_0, odometry between-factors with information 10 on every
  axis, one pose-to-point factor with information 2 per axis for each detection of an object
  with more than `fp_thre` detections.

No label-0 model, no marginals; an object's class is its most counted label (first on ties).
The published code places a detection, in rounds after the first, with the pose of the frame
*before* its own (an off-by-one in its indexing, under 0.03 m of ATE on the paper's scene);
this implementation uses the detection's own frame, as the rules state.

The scoring is exact but bounded with a k-d tree: `exp(-4 d^2) * c > alpha` needs
`d < sqrt(log(c / alpha) / 4)` with c at most the largest count of the label, so only objects
within that radius can win (`ObjectSet.best` equals the brute force `ObjectSet.best_brute`).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.graph import PoseGraph
from npslam_cli.core.optimize.problem import GraphNoise, Problem, Solution
from npslam_cli.core.optimize.tables import finish, iteration_frames, record, tables
from npslam_cli.io.artifacts import MapResult
from npslam_cli.progress import Progress
from npslam_cli.timing import timed

ODOM_SIGMA = 1.0 / np.sqrt(10.0)  # information diag(10, 10, 10)
MEAS_SIGMA = 1.0 / np.sqrt(2.0)  # information diag(2, 2)
NOISE = GraphNoise(float(ODOM_SIGMA), float(ODOM_SIGMA), float(MEAS_SIGMA))  # the objects' covariances use it too
_PENDING_MAX = 128  # objects created in a sweep are scored by brute force until the tree is rebuilt


class ObjectSet:
    """The objects of the published rules: positions and per-label counts; an object's id is its
    row (creation order, as the MATLAB array's), and an object with all-zero counts is gone."""

    def __init__(self, positions: np.ndarray, labels: np.ndarray, n_classes: int) -> None:
        n, dim = positions.shape
        cap = max(2 * n, 16)
        self.pos = np.zeros((cap, dim))
        self.counts = np.zeros((cap, n_classes), dtype=np.int64)
        self.pos[:n] = positions
        self.counts[np.arange(n), labels] = 1
        self.n = n
        self.cmax = self.counts[:n].max(axis=0) if n else np.zeros(n_classes, dtype=np.int64)
        self._tree: cKDTree | None = None
        self._indexed = np.zeros(0, dtype=np.int64)
        self._pending: list[int] = []

    def alive(self) -> np.ndarray:
        return np.flatnonzero(self.counts[: self.n].sum(axis=1) > 0)

    def rebuild(self) -> None:
        """Index the living objects' positions (call after positions change)."""
        self._indexed = self.alive()
        self._tree = cKDTree(self.pos[self._indexed]) if len(self._indexed) else None
        self._pending = []

    def add(self, x: np.ndarray, label: int) -> int:
        """A new object at x holding one count of `label`; returns its id."""
        if self.n == len(self.pos):
            self.pos = np.concatenate([self.pos, np.zeros_like(self.pos)])
            self.counts = np.concatenate([self.counts, np.zeros_like(self.counts)])
        j = self.n
        self.pos[j] = x
        self.counts[j, label] = 1
        self.cmax[label] = max(self.cmax[label], 1)
        self.n += 1
        self._pending.append(j)
        if len(self._pending) > _PENDING_MAX:
            self.rebuild()
        return j

    def join(self, j: int, label: int) -> None:
        self.counts[j, label] += 1
        self.cmax[label] = max(self.cmax[label], self.counts[j, label])

    def remove(self, j: int, label: int) -> None:
        self.counts[j, label] -= 1

    def _pick(self, ids: np.ndarray, x: np.ndarray, label: int, alpha: float) -> int:
        if not len(ids):
            return -1
        d2 = ((self.pos[ids] - x) ** 2).sum(axis=1)
        s = np.exp(-4.0 * d2) * self.counts[ids, label]
        b = int(np.argmax(s))  # ids ascending: ties go to the oldest object, as MATLAB's max
        return int(ids[b]) if s[b] > alpha else -1

    def best_brute(self, x: np.ndarray, label: int, alpha: float) -> int:
        """The object k joins (-1: a new one), scoring every object."""
        return self._pick(np.arange(self.n), x, label, alpha)

    def best(self, x: np.ndarray, label: int, alpha: float) -> int:
        """As best_brute, scoring only the objects within the radius where a score can exceed alpha."""
        c = float(self.cmax[label])
        if c <= alpha:
            return -1
        r = float(np.sqrt(np.log(c / alpha) / 4.0)) * (1.0 + 1e-9) + 1e-12
        near = self._indexed[:0]
        if self._tree is not None:
            near = self._indexed[np.sort(np.asarray(self._tree.query_ball_point(x, r), dtype=np.int64))]
        ids = np.concatenate([near, np.asarray(self._pending, dtype=np.int64)])  # ascending: pending ids are newer
        return self._pick(ids, x, label, alpha)


@timed("association")
def sweep(objs: ObjectSet, assign: np.ndarray, world: np.ndarray, labels: np.ndarray, alpha: float,
          brute: bool = False) -> int:
    """One DPsample pass, last detection to first (assign changes in place); returns how many
    detections changed object (a singleton that starts over as a singleton does not count)."""
    objs.rebuild()
    changed = 0
    for k in range(len(assign) - 1, -1, -1):
        lab, old = int(labels[k]), int(assign[k])
        objs.remove(old, lab)
        gone = objs.counts[old].sum() == 0
        j = objs.best_brute(world[k], lab, alpha) if brute else objs.best(world[k], lab, alpha)
        if j < 0:
            j = objs.add(world[k], lab)
            changed += not gone
        else:
            objs.join(j, lab)
            changed += j != old
        assign[k] = j
    return changed


@timed("solve")
def batch_solve(p: Problem, poses: np.ndarray, assign: np.ndarray, objs: ObjectSet, in_graph: np.ndarray,
                max_iterations: int) -> tuple[np.ndarray, float]:
    """The published solve; poses are returned and the graph's objects' positions written back."""
    g = PoseGraph(p.planar)
    rows = assign.copy()
    g.rows_of = lambda k: np.flatnonzero(rows == k)
    for t, row in enumerate(poses):
        g.add_pose(t, row)
    g.add_prior(0, p.odometry[0], p.prior_sigma)
    for t in range(1, len(poses)):
        g.add_odometry(t - 1, t, p.odometry[t - 1], p.odometry[t], ODOM_SIGMA, ODOM_SIGMA)
    w, _ = p.world(poses)
    member = np.isin(assign, in_graph)
    sums = np.zeros((objs.n, p.dim))
    np.add.at(sums, assign[member], w[member])
    n = np.bincount(assign[member], minlength=objs.n)
    for k in in_graph:
        loc = np.zeros(3)
        loc[: p.dim] = sums[k] / n[k]
        g.add_object(int(k), loc)
    cov = np.eye(3) * MEAS_SIGMA**2
    for i in np.flatnonzero(member):
        g.add_measurement(int(p.frame_index[i]), int(assign[i]), p.offset[i], cov)
    err = g.optimize(max_iterations)
    solved = g.objects()
    objs.pos[np.asarray(g.object_ids, dtype=np.int64)] = solved[:, : p.dim]
    # what was solved (the objects in_graph, the others' measurements -1): the final map's marginals come from it
    p.last_solution = Solution(g.poses(), {int(k): solved[n] for n, k in enumerate(g.object_ids)}, err, g,
                               np.where(member, assign, -1), NOISE)
    return p.last_solution.poses, err


def run_mu2016(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """The published rules (module docstring): `mu2016_rounds` rounds of a backward sweep and one solve."""
    C = len(p.classes)
    labels = p.label.astype(np.int64) - 1
    evidence = np.zeros((len(labels), C + 1))
    evidence[np.arange(len(labels)), p.label] = 1.0
    alpha0 = np.zeros(C + 1)  # class columns = normalised counts, p_false = 0
    w, _ = p.world(poses)
    objs = ObjectSet(w, labels, C)
    assign = np.arange(len(labels), dtype=np.int64)
    history: list[dict[str, float]] = []
    it_tables = []

    def snapshot(it: int, err: float, seconds: float, changed: int) -> tuple[dict[int, np.ndarray], dict[int, bool]]:
        alive = objs.alive()
        n_det = np.bincount(assign, minlength=objs.n)
        locs = {int(k): objs.pos[k].copy() for k in alive}
        keep = {int(k): bool(n_det[k] > cfg.mu2016_fp_thre) for k in alive}
        pose_df, obj_df, assoc = tables(p, poses, assign, locs, keep, alpha0, evidence)
        record(history, it, len(obj_df), int((assoc["object"] >= 0).sum()), err, seconds, changed)
        it_tables.append(iteration_frames(it, assoc, obj_df, pose_df))
        return locs, keep

    locs, keep = snapshot(0, 0.0, 0.0, 0)
    for r in range(1, cfg.mu2016_rounds + 1):
        t0 = time.perf_counter()
        if progress:
            progress("mu2016: associate", r - 1, cfg.mu2016_rounds)
        w, _ = p.world(poses)
        changed = sweep(objs, assign, w, labels, cfg.mu2016_dp_alpha)
        n_det = np.bincount(assign, minlength=objs.n)
        in_graph = np.flatnonzero(n_det > cfg.mu2016_fp_thre)
        if progress:
            progress("mu2016: solve", r - 1, cfg.mu2016_rounds)
        poses, err = batch_solve(p, poses, assign, objs, in_graph, cfg.lm_max_iterations)
        locs, keep = snapshot(r, err, time.perf_counter() - t0, changed)
    if progress:
        progress("mu2016: done", cfg.mu2016_rounds, cfg.mu2016_rounds)
    return finish(p, poses, assign, locs, keep, alpha0, evidence, "mu2016", history, it_tables, NOISE)

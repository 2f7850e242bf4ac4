"""What the robot saw under the current estimate, for the negative evidence (`negative`): the solved poses
and every detection in the world, and the frames that had a place well inside their view and detected
nothing near it. Only places well inside the view count (VIEW_RANGE, VIEW_FOV: the estimate's drift moves
them); a detection within NEAR of the place means the frame may have seen it; at most MAX_UNSEEN misses
count per place (misses in neighbouring frames are not independent).

Reading every solved pose after every update would cost O(frames) per update, O(frames^2) over a log. The
frames that may see a place are found on where each pose was when last read in full (`PoseSketch`: once the loop
closures and merges committed since may have moved a pose by half of VIEW_MARGIN, else every VIEW_REFRESH updates;
the newly solved poses in between), within VIEW_MARGIN of the sensor's range; only those are read now and tested on
their current pose.

How far a closure can move a solved pose: by about its innovation, the distance between the two ends it ties (the
object where the map had it and where the tracklet saw it). The solve spreads that gap over the loop, each pose taking
a share of it; poses before the loop move less still. So the innovations committed since the last full read, summed,
bound how stale the sketch is; most closures re-join an object seen a few seconds before, a gap of the detections'
noise, and leave the sketch as it was."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from npslam_cli.core.geometry import sensor_to_world

if TYPE_CHECKING:
    from npslam_cli.core.graph import IncrementalGraph
    from npslam_cli.core.optimize.problem import Problem

VIEW_RANGE, VIEW_FOV, NEAR, MAX_UNSEEN = 0.9, 0.8, 0.5, 5
VIEW_REFRESH = 25  # updates: every solved pose is read again this often (`PoseSketch`)
VIEW_MARGIN = 1.0  # m allowed for the map's corrections since a pose was last read


class SolvedPoses(Protocol):
    """What a View is read from (`replay._Replay`): the problem, the graph and the first frame not yet solved."""

    p: Problem
    g: IncrementalGraph
    now: int

    def pose_matrices(self, frames: np.ndarray) -> np.ndarray: ...


class PoseSketch:
    """Where each solved pose was when last read (`View`'s prefilter), and the log's detections by frame."""

    def __init__(self, p: Problem) -> None:
        self.xy = np.zeros((0, 2))
        self.updates = VIEW_REFRESH  # the first view reads every pose
        self.shift = 0.0  # the innovations of the closures and merges committed since the last full read (m)
        self.dets = np.argsort(p.frame_index, kind="stable")
        f = p.frame_index[self.dets]
        frames = np.arange(len(p.odometry) + 1)
        self.lo, self.hi = np.searchsorted(f, frames, side="left"), np.searchsorted(f, frames, side="right")

    def moved(self, by: float) -> None:
        """A loop closure or a merge was committed whose two ends were `by` m apart (module docstring): once those
        since the last full read add up to half of VIEW_MARGIN, the next view reads every pose again."""
        self.shift += by
        if self.shift > VIEW_MARGIN / 2:
            self.updates = VIEW_REFRESH

    def positions(self, rp: SolvedPoses, n: int) -> np.ndarray:
        """(n, 2) the solved poses 0..n-1 as last read: all of them when due (every VIEW_REFRESH updates, or once the
        closures committed since may have moved them: `moved`), else the new ones added."""
        if self.updates >= VIEW_REFRESH:
            self.xy = rp.g.solved_positions(n)
            self.updates, self.shift = 0, 0.0
        elif n > len(self.xy):
            self.xy = np.vstack([self.xy, rp.pose_matrices(np.arange(len(self.xy), n))[:, :2, 3]])
        return self.xy[:n]


class View:
    """The solved poses under the current estimate, read where a place may be in view (once per update)."""

    def __init__(self, rp: SolvedPoses, sketch: PoseSketch) -> None:
        p = rp.p
        self.rp, self.sketch = rp, sketch
        self.range = VIEW_RANGE * float(p.sensor_range)  # type: ignore[arg-type]
        self.half_fov = VIEW_FOV * float(p.sensor_fov) / 2.0  # type: ignore[arg-type]
        self.xy = sketch.positions(rp, rp.now)

    def misses(self, pts: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """(m,) frames of `frames` that had each place of `pts` (m, 2) well inside their view and detected
        nothing within NEAR of it (at most MAX_UNSEEN)."""
        frames = frames[frames < len(self.xy)]
        if not len(pts) or not len(frames):
            return np.zeros(len(pts), dtype=np.int64)
        reach = (self.range + VIEW_MARGIN) ** 2
        frames = frames[(((self.xy[frames][None] - pts[:, None]) ** 2).sum(axis=-1) <= reach).any(axis=0)]
        if not len(frames):
            return np.zeros(len(pts), dtype=np.int64)
        T = self.rp.pose_matrices(frames)
        rel = pts[:, None, :] - T[None, :, :2, 3]
        loc = np.einsum("fji,mfj->mfi", T[:, :2, :2], rel)
        seen = (np.hypot(loc[..., 0], loc[..., 1]) <= self.range) & (np.abs(np.arctan2(loc[..., 1], loc[..., 0]))
                                                                      <= self.half_fov)
        cols = np.flatnonzero(seen.any(axis=0))
        if len(cols):
            sk, p = self.sketch, self.rp.p
            lo, n = sk.lo[frames[cols]], sk.hi[frames[cols]] - sk.lo[frames[cols]]
            owner = np.repeat(np.arange(len(cols)), n)
            idx = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n) + np.arange(int(n.sum()))
            dets = sk.dets[idx]
            w = sensor_to_world(T[cols][owner], p.offset[dets])[:, :2]  # the detections in those frames, now
            near = ((w[None] - pts[:, None]) ** 2).sum(axis=-1) <= NEAR**2  # (m, D)
            hit = np.zeros((len(pts), len(cols)), dtype=np.int64)
            np.add.at(hit, (np.nonzero(near)[0], owner[np.nonzero(near)[1]]), 1)
            seen[:, cols] &= hit == 0
        return np.minimum(seen.sum(axis=1), MAX_UNSEEN)

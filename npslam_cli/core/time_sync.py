"""Time association: the nearest stamp, and a trajectory's pose at arbitrary times (what the
recording readers use to match frames, detections, odometry and ground truth)."""

from __future__ import annotations

import numpy as np
import pandas as pd


def nearest(stamps: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest of the sorted `stamps` to each `t`, and the time difference."""
    i = np.clip(np.searchsorted(stamps, t), 1, max(len(stamps) - 1, 1))
    lo = np.clip(i - 1, 0, len(stamps) - 1)
    hi = np.clip(i, 0, len(stamps) - 1)
    pick = np.where(np.abs(stamps[lo] - t) <= np.abs(stamps[hi] - t), lo, hi)
    return pick, np.abs(stamps[pick] - t)


def interpolate_poses(src: pd.DataFrame, t: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses (x y z qx qy qz qw) of a trajectory table at times `t`: linear in position, slerp in
    rotation; a time up to `tol` outside the trajectory takes its end pose. Returns poses and a
    mask of the times that were covered."""
    from scipy.spatial.transform import Rotation, Slerp

    src = src.sort_values("stamp")
    s = src["stamp"].to_numpy(dtype=float)
    xyz = src[["x", "y", "z"]].to_numpy(dtype=float)
    rot = Rotation.from_quat(src[["qx", "qy", "qz", "qw"]].to_numpy(dtype=float))
    ok = (t >= s[0] - tol) & (t <= s[-1] + tol)
    tc = np.clip(t, s[0], s[-1])
    out = np.zeros((len(t), 7))
    if len(s) == 1:
        out[:, :3], out[:, 3:] = xyz[0], rot[0].as_quat()
        return out, ok & (np.abs(t - s[0]) <= tol)
    out[:, :3] = np.column_stack([np.interp(tc, s, xyz[:, k]) for k in range(3)])
    out[:, 3:] = Slerp(s, rot)(tc).as_quat()
    return out, ok

"""Test helpers: the shared data folder and fabricators of poses and measurement logs with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import POSE_COLUMNS, planar, to_matrices, world_to_sensor
from npslam_cli.io.artifacts import MeasurementLog
from npslam_cli.io.checks import check_log

# ../shared/data beside the checkout (CI lays it there too); tests and benchmarks read the real data from here
SHARED_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def pose_table(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, dt: float = 0.1) -> pd.DataFrame:
    """Planar poses as a pose table (`frame, stamp, x y z qx qy qz qw`), frames 0.. at `dt` apart."""
    df = pd.DataFrame(planar(np.asarray(x, float), np.asarray(y, float), np.asarray(yaw, float)), columns=POSE_COLUMNS)
    df.insert(0, "stamp", np.arange(len(df)) * dt)
    df.insert(0, "frame", np.arange(len(df), dtype=np.int64))
    return df


def straight_poses(n: int, step: float = 0.1, y: float = 0.0) -> pd.DataFrame:
    """n poses along +x, `step` apart, heading 0."""
    return pose_table(np.arange(n) * step, np.full(n, y), np.zeros(n))


def out_and_back(n: int, step: float = 0.1, gap: float = 2.0) -> pd.DataFrame:
    """n poses out along +x, then n back along y = gap (heading pi): a place seen in two passes."""
    x = np.arange(n) * step
    return pose_table(np.concatenate([x, x[::-1]]), np.concatenate([np.zeros(n), np.full(n, gap)]),
                      np.concatenate([np.zeros(n), np.full(n, np.pi)]))


def fabricate_log(poses: pd.DataFrame, objects: np.ndarray, labels: list[str], max_range: float = 3.0,
                  sigma: float = 0.1, odometry: pd.DataFrame | None = None, score: float = 0.9,
                  rng: np.random.Generator | None = None) -> MeasurementLog:
    """A planar measurement log: every object within `max_range` of a true pose is detected once per frame at
    its true offset (plus N(0, sigma^2) noise when `rng` is given). `odometry` (default: the true poses) is
    what the log's odometry says; the ground truth is `poses` and `objects` (ids 0..K-1, `labels`)."""
    objects = np.asarray(objects, float)
    world = np.column_stack([objects[:, :2], np.zeros(len(objects))])
    T = to_matrices(poses[POSE_COLUMNS].to_numpy(float))
    rows = []
    for t in range(len(poses)):
        near = np.flatnonzero(np.linalg.norm(world[:, :2] - T[t, :2, 3], axis=1) <= max_range)
        if not len(near):
            continue
        o = world_to_sensor(np.repeat(T[t][None], len(near), axis=0), world[near])
        if rng is not None:
            o[:, :2] += rng.normal(0.0, sigma, (len(near), 2))
        for k, off in zip(near.tolist(), o, strict=True):
            rows.append({"frame": int(poses["frame"].iloc[t]), "stamp": float(poses["stamp"].iloc[t]), "label": labels[k],
                         "score": score, "x": float(off[0]), "y": float(off[1]), "z": 0.0, "gt_object": k})
    meas = pd.DataFrame(rows)
    meas.insert(0, "det", np.arange(len(meas), dtype=np.int64))
    meas["gt_object"] = meas["gt_object"].astype(np.int64)
    gt_objects = pd.DataFrame({"object": np.arange(len(objects), dtype=np.int64), "label": labels,
                               "x": world[:, 0], "y": world[:, 1], "z": 0.0})
    dataset = {"planar": True, "classes": sorted(set(labels)), "source": "fabricated",
               "noise": {"odom_sigma_xy": 0.02, "odom_sigma_theta": 0.01, "meas_sigma": sigma}}
    log = MeasurementLog(meas, (odometry if odometry is not None else poses).copy(), dataset, poses.copy(), gt_objects)
    return check_log(log, Path("fabricated"))


def drifted(poses: pd.DataFrame, start: int, stop: int, dx: float) -> pd.DataFrame:
    """The poses as a drifting dead reckoning would have them: x off by 0 up to frame `start`, then by a share
    growing linearly to `dx` at frame `stop`, and by `dx` after it (the headings stay true)."""
    out = poses.copy()
    ramp = np.clip((np.arange(len(out)) - start) / max(stop - start, 1), 0.0, 1.0)
    out["x"] = out["x"] + dx * ramp
    return out

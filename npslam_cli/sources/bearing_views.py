"""A simulated log seen by a camera without depth: every detection's bearing alone (core.bearings)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import to_matrices
from npslam_cli.io.records import MeasurementLog


def as_bearings(log: MeasurementLog, sigma: float, rng: np.random.Generator) -> MeasurementLog:
    """The log seen by a camera without depth: each detection of a true object the ray towards it from the true
    pose, each false one the ray through its drawn position, turned by a normal error of `sigma` rad (planar: in
    the plane; else about two axes across the ray), as bearing rows (core.bearings)."""
    m = log.measurements.copy()
    offset = m[["x", "y", "z"]].to_numpy(dtype=float).copy()
    gt = m["gt_object"].to_numpy() if "gt_object" in m.columns else np.full(len(m), -1)
    if log.gt_poses is not None and log.gt_objects is not None:
        objs = log.gt_objects.set_index("object")
        row_of = pd.Series(np.arange(len(log.gt_poses)), index=log.gt_poses["frame"].to_numpy())
        T = to_matrices(log.gt_poses[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(dtype=float))
        true = gt >= 0
        Ti = T[row_of.loc[m["frame"].to_numpy()[true]].to_numpy()]
        cols = [c for c in ("x", "y", "z") if c in objs.columns]
        P = np.zeros((int(true.sum()), 3))
        P[:, : len(cols)] = objs.loc[gt[true], cols].to_numpy(dtype=float)
        offset[true] = np.einsum("nji,nj->ni", Ti[:, :3, :3], P - Ti[:, :3, 3])
    if log.planar:
        ang = np.arctan2(offset[:, 1], offset[:, 0]) + rng.normal(0.0, sigma, len(m))
        u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(len(m))])
    else:
        u = offset / np.linalg.norm(offset, axis=1)[:, None]
        a = np.cross(u, np.where(np.abs(u[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
        a /= np.linalg.norm(a, axis=1)[:, None]
        b = np.cross(u, a)
        e = rng.normal(0.0, sigma, (len(m), 2))
        u = u + e[:, [0]] * a + e[:, [1]] * b
        u /= np.linalg.norm(u, axis=1)[:, None]
    m["x"], m["y"], m["z"] = u[:, 0], u[:, 1], u[:, 2]
    m["kind"] = "bearing"
    m["bearing_sigma"] = float(sigma)
    m = m.drop(columns=[c for c in ("cov",) if c in m.columns])
    dataset = {**log.dataset, "measurement": "bearing", "source": log.dataset.get("source", "") + " measurement=bearing"}
    dataset["noise"] = {**dataset.get("noise", {}), "bearing_sigma": float(sigma)}
    return MeasurementLog(m, log.odometry, dataset, log.gt_poses, log.gt_objects, log.source)

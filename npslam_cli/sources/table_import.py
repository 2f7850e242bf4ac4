"""`npslam import`: a user's own 3D detections and trajectory to a measurement log, without RGB-D.

The detections are a CSV or Parquet table, one row per detection: `stamp, label, score, x, y, z` (the centroid in
the sensor frame, meters) and optionally its covariance, either a `cov` column of 9 numbers (row-major 3x3, m²; in
a CSV a string of numbers separated by spaces, commas or semicolons) or the six columns `cov_xx, cov_xy, cov_xz,
cov_yy, cov_yz, cov_zz`. The trajectory is the body's pose in the world (T_world_body) in any format
`sources.trajectories` reads. `imports.sensor_to_body` (T_body_sensor) carries each centroid and its covariance
into the body frame, which is the log's sensor frame from then on (`dataset.json` frame_id).

Every distinct detection stamp is a frame; its pose is the trajectory interpolated there (linear in position,
slerp in rotation), and a stamp the trajectory does not cover within `imports.sync_tolerance` is refused with
the detection's row. A ground-truth trajectory, when given, is interpolated at the frames it covers.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import ImportConfig
from npslam_cli.core.time_sync import interpolate_poses
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import COV_COLUMNS, MeasurementLog, read_user_table, validate_table
from npslam_cli.sources.trajectories import read_trajectory

REQUIRED = ("stamp", "label", "score", "x", "y", "z")
_SPLIT = re.compile(r"[\s,;\[\]]+")


@dataclass
class ImportResult:
    """The log and what happened on the way (`import_summary.json`)."""

    log: MeasurementLog
    summary: dict[str, Any]


def _covariances(table: pd.DataFrame, path: Path) -> np.ndarray | None:
    """(N, 3, 3) covariances from `cov` (9 numbers) or the six `cov_*` columns, or None when the table has neither."""
    if "cov" in table.columns:
        out = np.empty((len(table), 9))
        for row, v in enumerate(table["cov"]):
            if v is None or (isinstance(v, float) and np.isnan(v)):
                raise InputError(path, f"row {row}, column cov: empty (9 numbers, row-major 3x3; or no cov column at all, "
                                       "for imports.meas_sigma)")
            try:
                vals = [float(s) for s in _SPLIT.split(v.strip()) if s] if isinstance(v, str) else list(np.asarray(v, float).ravel())
            except (TypeError, ValueError) as exc:
                raise InputError(path, f"row {row}, column cov: not numbers ({exc})") from exc
            if len(vals) != 9:
                raise InputError(path, f"row {row}, column cov: expected 9 numbers (row-major 3x3), found {len(vals)}")
            out[row] = vals
        return out.reshape(-1, 3, 3)
    have = [c for c in COV_COLUMNS if c in table.columns]
    if not have:
        return None
    if len(have) < len(COV_COLUMNS):
        missing = ", ".join(c for c in COV_COLUMNS if c not in table.columns)
        raise InputError(path, f"missing column(s) {missing} (the covariance needs all six cov_* columns, or a cov column)")
    v = {}
    for c in COV_COLUMNS:
        s = pd.to_numeric(table[c], errors="coerce")
        if s.isna().any():
            raise InputError(path, f"row {int(np.flatnonzero(s.isna().to_numpy())[0])}, column {c}: not a number")
        v[c] = s.to_numpy(float)
    rows = [[v["cov_xx"], v["cov_xy"], v["cov_xz"]], [v["cov_xy"], v["cov_yy"], v["cov_yz"]],
            [v["cov_xz"], v["cov_yz"], v["cov_zz"]]]
    return np.moveaxis(np.array(rows), 2, 0)


def sensor_to_body(cfg: ImportConfig) -> np.ndarray:
    """T_body_sensor as a 4x4 matrix (`imports.sensor_to_body`: x, y, z, qx, qy, qz, qw)."""
    from scipy.spatial.transform import Rotation

    x, y, z, *q = cfg.sensor_to_body
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(q) / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def read_detections(path: Path, cfg: ImportConfig) -> tuple[pd.DataFrame, np.ndarray | None]:
    """The detection table in the body frame: its rows in file order (a row's number is its `det`), the
    centroids carried by `sensor_to_body`, and their covariances (or None)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "detection table not found")
    table = read_user_table(path)
    missing = [c for c in REQUIRED if c not in table.columns]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)} (a detection table has stamp, label, score, x, y, z "
                               "and optionally cov or cov_xx..cov_zz)")
    if table.empty:
        raise InputError(path, "no detections")
    det = table[list(REQUIRED)].copy()
    det["label"] = det["label"].astype(str)
    det.insert(0, "frame", 0)
    det.insert(0, "det", np.arange(len(det), dtype=np.int64))
    det = validate_table(det, "measurements", path)  # row R, column C: the problem (numbers, bounds, score in [0, 1])
    cov = _covariances(table, path)
    T = sensor_to_body(cfg)
    R, t = T[:3, :3], T[:3, 3]
    xyz = det[["x", "y", "z"]].to_numpy(float) @ R.T + t
    det[["x", "y", "z"]] = xyz
    if cov is not None:
        if not np.isfinite(cov).all():
            raise InputError(path, f"row {int(np.flatnonzero(~np.isfinite(cov).all(axis=(1, 2)))[0])}: the covariance is not finite")
        cov = R @ cov @ R.T
    return det, cov


def import_log(detections: Path, trajectory: Path, cfg: ImportConfig, groundtruth: Path | None = None) -> ImportResult:
    """`npslam import` without the writing: the measurement log of a detection table and a trajectory."""
    det, cov = read_detections(detections, cfg)
    keep = det["score"].to_numpy(float) >= cfg.min_score
    dropped = int((~keep).sum())
    rows = np.flatnonzero(keep)
    det = det.iloc[rows].reset_index(drop=True)
    cov = cov[rows] if cov is not None else None
    if det.empty:
        raise InputError(detections, f"no detection scores imports.min_score = {cfg.min_score:g} or more")
    odom_src, odom_note = read_trajectory(Path(trajectory), cfg.trajectory_format, cfg.trajectory_topic)
    stamps = np.unique(det["stamp"].to_numpy(float))
    poses, ok = interpolate_poses(odom_src, stamps, cfg.sync_tolerance)
    if not ok.all():
        bad = stamps[int(np.flatnonzero(~ok)[0])]
        row = int(rows[int(np.flatnonzero(det["stamp"].to_numpy(float) == bad)[0])])
        s = odom_src["stamp"].to_numpy(float)
        raise InputError(detections, f"row {row}: stamp {bad:.9g} is outside the trajectory {Path(trajectory).name} "
                                     f"({s.min():.9g} to {s.max():.9g}, ± imports.sync_tolerance {cfg.sync_tolerance:g} s)")
    odom = pd.DataFrame(poses, columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
    odom.insert(0, "stamp", stamps)
    odom.insert(0, "frame", np.arange(len(stamps), dtype=np.int64))
    det["frame"] = np.searchsorted(stamps, det["stamp"].to_numpy(float)).astype(np.int64)
    det["det"] = np.arange(len(det), dtype=np.int64)
    if cov is not None:
        det["cov"] = [c.reshape(-1).tolist() for c in cov]
    det = det.sort_values(["frame", "det"], kind="stable").reset_index(drop=True)
    det["det"] = np.arange(len(det), dtype=np.int64)
    gt = None
    gt_note: dict[str, Any] = {}
    if groundtruth is not None:
        gt_src, note = read_trajectory(Path(groundtruth), cfg.groundtruth_format, cfg.groundtruth_topic)
        gposes, gok = interpolate_poses(gt_src, stamps, cfg.sync_tolerance)
        idx = np.flatnonzero(gok)
        if not len(idx):
            raise InputError(groundtruth, "the ground truth covers none of the detections' stamps")
        gt = pd.DataFrame(gposes[idx], columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
        gt.insert(0, "stamp", stamps[idx])
        gt.insert(0, "frame", idx.astype(np.int64))
        gt_note = {"groundtruth": note, "ground_truth_frames": len(idx)}
    classes = sorted(set(det["label"]))
    dataset = {"planar": False, "classes": classes, "frame_id": cfg.frame_id, "source": str(detections),
               "noise": {"odom_sigma_xy": cfg.odom_sigma_xy, "odom_sigma_theta": cfg.odom_sigma_theta,
                         "meas_sigma": cfg.meas_sigma}}
    log = MeasurementLog(validate_table(det, "measurements", detections), validate_table(odom, "odometry", trajectory),
                         dataset, gt)
    summary = {"detections_in": int(len(keep)), "measurements_out": len(det), "dropped_low_score": dropped,
               "frames": len(stamps), "classes": classes, "trajectory": odom_note, "covariance": "table" if cov is not None
               else f"imports.meas_sigma {cfg.meas_sigma:g} m", "sensor_to_body": list(cfg.sensor_to_body),
               "frame_id": cfg.frame_id, **gt_note}
    return ImportResult(log, summary)

"""The checks every measurement log passes before a stage uses it (folder, dataset loader, simulate,
detect-ingest): strictly increasing stamps, unit quaternions, positive-definite covariances in
sane bounds, known ground-truth ids, a pose and a measurement at least."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from npslam_cli.errors import InputError
from npslam_cli.io.table_files import check_document

if TYPE_CHECKING:
    from npslam_cli.io.records import MeasurementLog

QUAT_TOL = 0.01  # a quaternion norm this close to 1 is rounding (normalised); further off, not a rotation

MIN_VARIANCE = 1e-10  # m^2: bounds on a measurement covariance's eigenvalues (10 um .. 1 km sigma)
MAX_VARIANCE = 1e6
MIN_RANGE = 1e-3  # m: a centroid closer to the sensor has no bearing


def _where(folder: Path, name: str) -> tuple[Path, str]:
    """The file a problem is in: `folder/name` when it is there (a log folder), else the folder or dataset
    file the log came from, with the table named in the text."""
    folder = Path(folder)
    if (folder / name).is_file():
        return folder / name, ""
    return folder, f"{name.removesuffix('.parquet').removesuffix('.json')}: "


def check_poses(poses: pd.DataFrame, folder: Path, name: str = "odometry.parquet") -> pd.DataFrame:
    """Poses that are rotations in time order: unit quaternions (normalised within QUAT_TOL, refused beyond)
    and stamps that increase strictly with the frame. Returns the table sorted by frame."""
    path, pre = _where(folder, name)
    if poses.empty:
        raise InputError(path, f"{pre}no poses (a log needs one pose per frame)")
    poses = poses.sort_values("frame", kind="stable").reset_index(drop=True)
    q = poses[["qx", "qy", "qz", "qw"]].to_numpy(dtype=float)
    with np.errstate(over="ignore"):  # a norm of inf is refused just below
        norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOL
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"{pre}frame {int(poses['frame'].iloc[row])}: the quaternion's norm is {norm[row]:.6g}, "
                         f"not 1 (a rotation is a unit quaternion; within {QUAT_TOL} of 1 it is normalised)")
    poses[["qx", "qy", "qz", "qw"]] = q / norm[:, None]
    stamps = poses["stamp"].to_numpy(dtype=float)
    back = np.flatnonzero(np.diff(stamps) <= 0)
    if len(back):
        k = int(back[0])
        f0, f1 = int(poses["frame"].iloc[k]), int(poses["frame"].iloc[k + 1])
        raise InputError(path, f"{pre}frame {f1}: stamp {stamps[k + 1]:.9g} is not after frame {f0}'s ({stamps[k]:.9g}): "
                         "stamps must increase strictly with the frame")
    return poses


def check_measurements(meas: pd.DataFrame, planar: bool, folder: Path) -> None:
    """Measurements a solver can use: at least one, not at the sensor's origin, and (with `cov`) positive
    definite covariances with variances in [MIN_VARIANCE, MAX_VARIANCE]."""
    path, pre = _where(folder, "measurements.parquet")
    if meas.empty:
        raise InputError(path, f"{pre}no measurements (nothing to map: a log needs at least one detection)")
    d = 2 if planar else 3
    xyz = meas[["x", "y", "z"]].to_numpy(dtype=float)[:, :d]
    near = np.linalg.norm(xyz, axis=1) < MIN_RANGE
    if near.any():
        row = int(np.flatnonzero(near)[0])
        raise InputError(path, f"{pre}row {row} (det {int(meas['det'].iloc[row])}): the measurement is at the sensor's "
                         f"origin (closer than {MIN_RANGE} m): it has no bearing")
    if "cov" not in meas.columns:
        return
    cov = np.stack([np.asarray(c, dtype=float).reshape(3, 3) for c in meas["cov"]])[:, :d, :d]
    asym = np.abs(cov - cov.transpose(0, 2, 1)).max(axis=(1, 2)) > 1e-9 * np.maximum(1.0, np.abs(cov).max(axis=(1, 2)))
    eig = np.linalg.eigvalsh((cov + cov.transpose(0, 2, 1)) / 2.0)
    bad = asym | (eig[:, 0] < MIN_VARIANCE) | (eig[:, -1] > MAX_VARIANCE)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        what = "not symmetric" if asym[row] else (
            f"eigenvalues {', '.join(f'{v:.3g}' for v in eig[row])} m², each must lie in [{MIN_VARIANCE:g}, {MAX_VARIANCE:g}]")
        raise InputError(path, f"{pre}row {row} (det {int(meas['det'].iloc[row])}), column cov: not a usable covariance "
                         f"({what}): it must be symmetric positive definite")


def check_log(log: MeasurementLog, folder: Path) -> MeasurementLog:
    """Cross-check a measurement log (a folder's or a dataset loader's; `folder` names it in errors): poses
    (`check_poses`), measurements (`check_measurements`), frames, labels and ground-truth object ids that
    exist. Returns the log with its poses sorted by frame and quaternions normalised."""
    check_document(log.dataset, _where(folder, "dataset.json")[0], "dataset")  # an in-memory or loader's log too
    log.odometry = check_poses(log.odometry, folder)
    if log.gt_poses is not None:
        log.gt_poses = check_poses(log.gt_poses, folder, "ground_truth/poses.parquet")
    meas = log.measurements
    check_measurements(meas, log.planar, folder)
    path, pre = _where(folder, "measurements.parquet")
    unknown = ~meas["frame"].isin(log.odometry["frame"])
    if unknown.any():
        row = int(np.flatnonzero(unknown.to_numpy())[0])
        raise InputError(path, f"{pre}row {row}: frame {int(meas['frame'].iloc[row])} is not in odometry.parquet")
    classes = list(log.dataset["classes"])
    unknown_label = ~meas["label"].isin(classes)
    if unknown_label.any():
        row = int(np.flatnonzero(unknown_label.to_numpy())[0])
        raise InputError(path, f"{pre}row {row}: label {meas['label'].iloc[row]!r} is not among dataset.json classes")
    if len(set(classes)) != len(classes):
        dup = next(c for c in classes if classes.count(c) > 1)
        raise InputError(_where(folder, "dataset.json")[0], f"classes: {dup!r} is listed twice (class names must be unique)")
    if log.gt_objects is not None:
        odd = ~log.gt_objects["label"].isin(classes)
        if odd.any():
            row = int(np.flatnonzero(odd.to_numpy())[0])
            gt_path, gt_pre = _where(folder, "ground_truth/objects.parquet")
            raise InputError(gt_path, f"{gt_pre}row {row} (object {int(log.gt_objects['object'].iloc[row])}), column label: "
                             f"{log.gt_objects['label'].iloc[row]!r} is not among dataset.json classes")
    if "gt_object" in meas.columns and log.gt_objects is not None:
        stray = (meas["gt_object"] >= 0) & ~meas["gt_object"].isin(log.gt_objects["object"])
        if stray.any():
            row = int(np.flatnonzero(stray.to_numpy())[0])
            raise InputError(path, f"{pre}row {row}: gt_object {int(meas['gt_object'].iloc[row])} is not in "
                             "ground_truth/objects.parquet (-1 marks a false positive)")
    return log



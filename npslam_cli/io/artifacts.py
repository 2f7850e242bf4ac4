"""One read/write pair per artifact, each checked against its schema in data_schemas/."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq  # noqa: F401 (artifacts.pq: tests replace its write_table)

from npslam_cli.errors import InputError
from npslam_cli.io.checks import QUAT_TOL, check_log, check_poses
from npslam_cli.io.records import MapResult, MeasurementLog
from npslam_cli.io.table_files import (  # noqa: F401 (their public paths were artifacts')
    SCHEMA_DIR,
    check_document,
    read_json,
    read_table,
    read_user_table,
    schema,
    validate_table,
    write_json,
    write_table,
)

LOG_FILES = ("measurements.parquet", "odometry.parquet", "dataset.json")

# objects.parquet: the marginal covariance of each object's position (map frame, m²; optional in the schema)
COV_COLUMNS = ("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz")


def read_log(folder: Path) -> MeasurementLog:
    """Read and cross-check a measurement log folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder (expected a measurement log)")
    meas = read_table(folder / "measurements.parquet", "measurements")
    odom = read_table(folder / "odometry.parquet", "odometry")
    dataset = read_json(folder / "dataset.json", "dataset")
    gt_dir = folder / "ground_truth"
    gt_poses = gt_objects = None
    if (gt_dir / "poses.parquet").exists():
        gt_poses = read_table(gt_dir / "poses.parquet", "poses")
    if (gt_dir / "objects.parquet").exists():
        gt_objects = read_table(gt_dir / "objects.parquet", "gt_objects")
    return check_log(MeasurementLog(meas, odom, dataset, gt_poses, gt_objects, source=folder), folder)


def write_log(log: MeasurementLog, folder: Path) -> list[Path]:
    """Write a measurement log (Parquet + dataset.json, and the ground-truth poses also as
    ground_truth/trajectory.tum for evo); returns the files written."""
    written = [folder / "measurements.parquet", folder / "odometry.parquet", folder / "dataset.json"]
    write_table(log.measurements, written[0], "measurements")
    write_table(log.odometry, written[1], "odometry")
    write_json(log.dataset, written[2], "dataset")
    if log.gt_poses is not None:
        written.append(folder / "ground_truth" / "poses.parquet")
        write_table(log.gt_poses, written[-1], "poses")
        written.append(folder / "ground_truth" / "trajectory.tum")
        write_tum(log.gt_poses, written[-1])
    if log.gt_objects is not None:
        written.append(folder / "ground_truth" / "objects.parquet")
        write_table(log.gt_objects, written[-1], "gt_objects")
    return written


NOTES_FILE = "solver_notes.json"  # MapResult.notes, when the solver held a variable


def log_digest(log: MeasurementLog) -> str:
    """A fingerprint of a log's measurements (their scalar columns) and frames, so the API can tell a map made from
    another log, as the CLI tells it by its manifest's hashes (not the poses: checking a log renormalises them)."""
    import hashlib

    h = hashlib.sha256()
    for df in (log.measurements, log.odometry[["frame", "stamp"]]):
        cols = [c for c in df.columns if c != "cov"]
        h.update(",".join(map(str, cols)).encode())
        h.update(pd.util.hash_pandas_object(df[cols], index=False).to_numpy().tobytes())
    return h.hexdigest()


def write_map(result: MapResult, folder: Path) -> list[Path]:
    """Write a map result: Parquet tables and a TUM trajectory."""
    files = {
        "poses.parquet": (result.poses, "poses"),
        "objects.parquet": (result.objects, "objects"),
        "associations.parquet": (result.associations, "associations"),
        "iterations.parquet": (result.iterations, "iterations"),
        "iteration_associations.parquet": (result.iteration_associations, "iteration_associations"),
        "iteration_objects.parquet": (result.iteration_objects, "iteration_objects"),
        "iteration_poses.parquet": (result.iteration_poses, "iteration_poses"),
    }
    written = []
    for fname, (df, name) in files.items():
        if df is not None:
            write_table(df, folder / fname, name)
            written.append(folder / fname)
    write_tum(result.poses, folder / "trajectory.tum")
    written.append(folder / "trajectory.tum")
    if result.noise is not None:
        (folder / "noise.json").write_text(json.dumps(result.noise, indent=2, sort_keys=True, allow_nan=False) + "\n")
        written.append(folder / "noise.json")
    if result.notes:
        write_json(result.notes, folder / NOTES_FILE)
        written.append(folder / NOTES_FILE)
    return written


def read_map(folder: Path) -> MapResult:
    """Read a map result folder (fbf-init or optimize output)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder (expected an fbf-init or optimize output)")
    poses = check_poses(read_table(folder / "poses.parquet", "poses"), folder, "poses.parquet")
    objects = read_table(folder / "objects.parquet", "objects")
    assoc = read_table(folder / "associations.parquet", "associations")
    opt: dict[str, pd.DataFrame | None] = {}
    for name in ("iterations", "iteration_associations", "iteration_objects", "iteration_poses"):
        p = folder / f"{name}.parquet"
        opt[name] = read_table(p, name) if p.exists() else None
    bad = ~assoc["object"].isin(objects["object"]) & (assoc["object"] >= 0)
    if bad.any():
        row = int(np.flatnonzero(bad.to_numpy())[0])
        raise InputError(folder / "associations.parquet", f"row {row}: unknown object {assoc['object'].iloc[row]}")
    method = "unknown"  # without a manifest nothing says which method made the map
    manifest = folder / "manifest.json"
    if manifest.exists():
        meta = read_json(manifest, "manifest")
        method = "ol" if meta["stage"] == "fbf-init" else str(meta["config"].get("optimize", {}).get("method", "ol"))
    noise = read_json(folder / "noise.json", "noise") if (folder / "noise.json").exists() else None
    notes = json.loads((folder / NOTES_FILE).read_text()) if (folder / NOTES_FILE).exists() else None
    return MapResult(poses, objects, assoc, opt["iterations"], opt["iteration_associations"],
                     opt["iteration_objects"], method, opt["iteration_poses"], noise=noise, notes=notes)


def write_tum(poses: pd.DataFrame, path: Path) -> None:
    """A TUM trajectory file: `timestamp tx ty tz qx qy qz qw` (readable by evo)."""
    cols = ["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"]
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(f"{v:.9f}" for v in row) for row in poses[cols].to_numpy()]
    path.write_text("\n".join(lines) + "\n")


def read_tum(path: Path) -> pd.DataFrame:
    """Read a TUM trajectory file into pose rows (frame = row number)."""
    if not path.is_file():
        raise InputError(path, "file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise InputError(path, f"line {lineno}: TUM trajectory rows need 8 entries, found {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError as exc:
            raise InputError(path, f"line {lineno}: not a number ({exc})") from exc
    if not rows:
        raise InputError(path, "no poses")
    arr = np.asarray(rows)
    with np.errstate(over="ignore"):
        norm = np.linalg.norm(arr[:, 4:8], axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOL
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"pose {k}: the quaternion's norm is {norm[k]:.6g}, not 1 (not a rotation)")
    arr[:, 4:8] /= norm[:, None]  # files round quaternions to a few decimals
    df = pd.DataFrame(arr, columns=["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"])
    df.insert(0, "frame", np.arange(len(df), dtype=np.int64))
    return validate_table(df, "poses", path)


def cov_matrices(meas: pd.DataFrame, default_sigma: float, planar: bool) -> np.ndarray:
    """The (N, 3, 3) sensor-frame covariance of every measurement (from `cov` or a default)."""
    n = len(meas)
    if "cov" in meas.columns:
        cov = np.stack([np.asarray(c, dtype=float).reshape(3, 3) for c in meas["cov"]]) if n else np.zeros((0, 3, 3))
    else:
        cov = np.tile(np.eye(3) * default_sigma**2, (n, 1, 1))
    if planar:
        cov[:, 2, :] = 0.0
        cov[:, :, 2] = 0.0
    return cov

"""One read/write pair per artifact, each checked against its schema in data_schemas/."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from npslam_cli.errors import InputError

QUAT_TOL = 0.01  # a quaternion norm this close to 1 is rounding (normalised); further off, not a rotation


def _schema_dir() -> Path:
    """The artifact schemas: npslam_cli/io/schemas in an installed package (in a checkout, a symlink to
    data_schemas/), else the checkout's data_schemas/."""
    here = Path(__file__).resolve().parent
    for folder in (here / "schemas", here.parents[1] / "data_schemas"):
        if (folder / "poses.schema.json").is_file():
            return folder
    return here.parents[1] / "data_schemas"


SCHEMA_DIR = _schema_dir()


@cache
def schema(name: str) -> dict[str, Any]:
    """The JSON Schema of an artifact, by name (`measurements`, `poses`, ...)."""
    path = SCHEMA_DIR / f"{name}.schema.json"
    return dict(json.loads(path.read_text()))


def validate_table(df: pd.DataFrame, name: str, path: Path | str) -> pd.DataFrame:
    """Check a table against its row schema, column by column; raise InputError naming the problem."""
    sch = schema(name)
    props: dict[str, Any] = sch["properties"]
    missing = [c for c in sch["required"] if c not in df.columns]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)} (a {name} table needs them)")
    specs = list(props.items())
    for col in df.columns:  # patternProperties: a column no property names, by the first pattern it matches
        pattern = next((v for k, v in sch.get("patternProperties", {}).items() if re.search(k, str(col))), None)
        if col not in props and pattern is not None:
            specs.append((str(col), pattern))
    for col, spec in specs:
        if col not in df.columns:
            continue
        s = df[col]
        kind = spec["type"]
        if kind == "integer":
            if not pd.api.types.is_integer_dtype(s):
                if pd.api.types.is_float_dtype(s) and s.notna().all() and (s % 1 == 0).all():
                    df[col] = s.astype("int64")
                    s = df[col]
                else:
                    raise InputError(path, f"column {col}: expected integers, found {s.dtype}")
        elif kind == "number":
            if not pd.api.types.is_numeric_dtype(s) or pd.api.types.is_bool_dtype(s):
                raise InputError(path, f"column {col}: expected numbers, found {s.dtype}")
            bad = ~np.isfinite(s.to_numpy(dtype=float))
            if bad.any():
                raise InputError(path, f"row {int(np.flatnonzero(bad)[0])}, column {col}: not a finite number")
        elif kind == "string":
            if not (pd.api.types.is_string_dtype(s) or s.dtype == object) or s.isna().any():
                raise InputError(path, f"column {col}: expected strings")
            df[col] = s.astype(str)
        elif kind == "array":
            _check_arrays(s, spec, col, path)
            continue
        vals = df[col]
        if "minimum" in spec and (vals < spec["minimum"]).any():
            row = int(np.flatnonzero((vals < spec["minimum"]).to_numpy())[0])
            raise InputError(path, f"row {row}, column {col}: {vals.iloc[row]:g} is below {spec['minimum']:g}{_bound(spec)}")
        if "maximum" in spec and (vals > spec["maximum"]).any():
            row = int(np.flatnonzero((vals > spec["maximum"]).to_numpy())[0])
            raise InputError(path, f"row {row}, column {col}: {vals.iloc[row]:g} is above {spec['maximum']:g}{_bound(spec)}")
        if spec.get("x-unique") and vals.duplicated().any():
            row = int(np.flatnonzero(vals.duplicated().to_numpy())[0])
            raise InputError(path, f"row {row}, column {col}: duplicate value {vals.iloc[row]}")
    return df


def _bound(spec: dict[str, Any]) -> str:
    return f" ({spec['x-bound']})" if "x-bound" in spec else ""


def _check_arrays(s: pd.Series, spec: dict[str, Any], col: str, path: Path | str) -> None:
    n = spec.get("minItems")
    for row, v in enumerate(s):
        arr = np.asarray(v, dtype=float) if v is not None else np.empty(0)
        if n is not None and arr.shape != (n,):
            raise InputError(path, f"row {row}, column {col}: expected {n} numbers, found {arr.size}")
        if not np.isfinite(arr).all():
            raise InputError(path, f"row {row}, column {col}: not finite")


def read_user_table(path: Path) -> pd.DataFrame:
    """A table a user gives (CSV, or Parquet by its suffix), unvalidated; one InputError when it cannot be read."""
    try:
        return pd.read_parquet(path) if Path(path).suffix.lower() == ".parquet" else pd.read_csv(path)
    except Exception as exc:  # pandas/pyarrow raise many kinds
        kind = Path(path).suffix.lower()[1:].upper() or "CSV"
        raise InputError(path, f"not a readable {kind} table ({' '.join(str(exc).split())})") from exc


def read_table(path: Path, name: str) -> pd.DataFrame:
    """Read a Parquet artifact and validate it."""
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        df = pq.read_table(path).to_pandas()
    except (pa.ArrowException, OSError) as exc:
        raise InputError(path, f"not a readable Parquet file ({str(exc).splitlines()[0]})") from exc
    return validate_table(df, name, path)


def write_table(df: pd.DataFrame, path: Path, name: str) -> None:
    """Validate and write a Parquet artifact (deterministic: no pandas index)."""
    validate_table(df, name, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), path)


def read_json(path: Path, name: str) -> dict[str, Any]:
    """Read a JSON artifact and validate it with jsonschema."""
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from exc
    check_document(data, path, name)
    return dict(data)


def _not_finite(data: Any, where: tuple[str, ...] = ()) -> tuple[tuple[str, ...], float] | None:
    """The first NaN or infinite number in a JSON document (Python's json reads NaN, Infinity and 1e999)."""
    if isinstance(data, float) and not math.isfinite(data):
        return where, data
    items = data.items() if isinstance(data, dict) else enumerate(data) if isinstance(data, list) else ()
    for k, v in items:
        hit = _not_finite(v, (*where, str(k)))
        if hit is not None:
            return hit
    return None


def check_document(data: Any, path: Path, name: str) -> None:
    """A JSON document against its schema, with finite numbers only (a schema's bounds let NaN through); an
    InputError naming `path` and the entry."""
    bad = _not_finite(data)
    if bad is not None:
        raise InputError(path, f"{'/'.join(bad[0]) or 'top level'}: {bad[1]} is not a finite number")
    try:
        jsonschema.validate(data, schema(name))
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "top level"
        raise InputError(path, f"{where}: {exc.message}") from exc


def write_json(data: dict[str, Any], path: Path, name: str | None = None) -> None:
    """Write a JSON artifact (validated when it has a schema)."""
    if name is not None:
        jsonschema.validate(data, schema(name))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


@dataclass
class MeasurementLog:
    """What `simulate` and `detect-ingest` write and every later stage reads."""

    measurements: pd.DataFrame
    odometry: pd.DataFrame
    dataset: dict[str, Any]
    gt_poses: pd.DataFrame | None = None
    gt_objects: pd.DataFrame | None = None
    source: Path | None = field(default=None, compare=False)

    def __repr__(self) -> str:  # counts and names, not the DataFrames (io.display)
        from npslam_cli.io.display import log_repr

        return log_repr(self)

    def _repr_html_(self) -> str:
        from npslam_cli.io.display import log_html

        return log_html(self)

    @property
    def planar(self) -> bool:
        return bool(self.dataset["planar"])

    @property
    def has_gt_objects(self) -> bool:
        m = self.measurements
        return "gt_object" in m.columns and self.gt_objects is not None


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
    from npslam_cli.io.checks import check_log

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


@dataclass
class MapResult:
    """What `fbf-init` and `optimize` write: a trajectory, objects and the association."""

    poses: pd.DataFrame
    objects: pd.DataFrame
    associations: pd.DataFrame
    iterations: pd.DataFrame | None = None
    iteration_associations: pd.DataFrame | None = None
    iteration_objects: pd.DataFrame | None = None
    method: str = "ol"
    iteration_poses: pd.DataFrame | None = None
    timing: dict[str, Any] | None = None  # wall seconds per part and per iteration (timing.json, never hashed)
    noise: dict[str, Any] | None = None  # the noise the method estimated, beside the stated (noise.json; np-graph)
    log_digest: str | None = None  # the API's: `log_digest` of the in-memory log it was made from (a folder: its manifest)
    notes: dict[str, Any] | None = None  # what the solver had to do to go on (solver_notes.json; core.optimize.held_notes)
    config: dict[str, Any] | None = field(default=None, compare=False)  # the API's optimize section, for npslam.save

    def __repr__(self) -> str:  # method and counts, not the DataFrames (io.display)
        from npslam_cli.io.display import map_repr

        return map_repr(self)

    def _repr_html_(self) -> str:
        from npslam_cli.io.display import map_html

        return map_html(self)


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
    from npslam_cli.io.checks import check_poses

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

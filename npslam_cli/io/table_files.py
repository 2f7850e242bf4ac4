"""Parquet tables and JSON documents read and written against their schemas in data_schemas/
(`validate_table`, `check_document`): one-line InputErrors naming the file, the row and the column."""

from __future__ import annotations

import json
import math
import re
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from npslam_cli.errors import InputError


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


@cache
def _validator(name: str) -> Any:
    """The schema's jsonschema validator, its schema checked once (jsonschema.validate checks it on every call)."""
    sch = schema(name)
    cls = jsonschema.validators.validator_for(sch)
    cls.check_schema(sch)
    return cls(sch)


def _validate(data: Any, name: str) -> None:
    """jsonschema.validate(data, schema(name)) with the validator built once: its best-matching error raised."""
    error = jsonschema.exceptions.best_match(_validator(name).iter_errors(data))
    if error is not None:
        raise error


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
        _validate(data, name)
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "top level"
        raise InputError(path, f"{where}: {exc.message}") from exc


def write_json(data: dict[str, Any], path: Path, name: str | None = None) -> None:
    """Write a JSON artifact (validated when it has a schema)."""
    if name is not None:
        _validate(data, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")

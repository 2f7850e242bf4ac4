"""Ground-truth objects for detect-ingest (`--groundtruth-objects FILE`), in the ground-truth trajectory's frame.

Two formats, told apart by the file's extension:

- `.csv` / `.parquet`: a table with columns `label, x, y, z` (meters) and optionally `object` (integer ids;
  default: the row number); other columns are ignored;
- anything else: text rows `x y z yaw sx sy sz [label]` (whitespace or commas, `#` comments), the cuboid of
  CubeSLAM and of `truth_objects_benchun123.txt`: the centre, the yaw and the half sizes. Only the centre is
  kept (the objects artifact has a position per object); rows without a label take `ingest.label`.

`assign_truth` gives the measurements their `gt_object` only where it is unambiguous: when every label
the measurements have belongs to exactly one true object, each measurement is that object.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import read_user_table, validate_table

TABLE_SUFFIXES = (".csv", ".parquet")
CUBOID_FIELDS = ("x", "y", "z", "yaw", "sx", "sy", "sz")


def read_truth_objects(path: Path, label: str) -> pd.DataFrame:
    """The ground-truth objects of `path` as a `gt_objects` table (object, label, x, y, z); one InputError
    naming the file, the row and the problem when it is not one of the two formats."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "ground-truth objects: file not found")
    df = _table(path) if path.suffix.lower() in TABLE_SUFFIXES else _cuboids(path, label)
    if df.empty:
        raise InputError(path, "no ground-truth objects in the file")
    return validate_table(df, "gt_objects", path).reset_index(drop=True)


def _table(path: Path) -> pd.DataFrame:
    df = read_user_table(path)
    missing = [c for c in ("label", "x", "y", "z") if c not in df.columns]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)} (ground-truth objects: object,label,x,y,z)")
    if "object" not in df.columns:
        df.insert(0, "object", np.arange(len(df), dtype=np.int64))
    return df[["object", "label", "x", "y", "z"]].copy()


def _cuboids(path: Path, label: str) -> pd.DataFrame:
    from npslam_cli.sources.ingest.detections import read_text

    rows = []
    for lineno, line in enumerate(read_text(path).splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.replace(",", " ").split()
        if len(parts) not in (7, 8):
            raise InputError(path, f"line {lineno}: expected 7 numbers 'x y z yaw sx sy sz' (and a label), found "
                             f"{len(parts)} field(s)")
        try:
            vals = [float(v) for v in parts[:7]]
        except ValueError as exc:
            raise InputError(path, f"line {lineno}: {' '.join(str(exc).split())} (expected x y z yaw sx sy sz)") from exc
        bad = next((n for n, v in zip(CUBOID_FIELDS, vals, strict=True) if not math.isfinite(v)), None)
        if bad is not None:
            raise InputError(path, f"line {lineno}: {bad} is not a finite number")
        neg = next((n for n, v in zip(CUBOID_FIELDS[4:], vals[4:], strict=True) if v < 0), None)
        if neg is not None:
            raise InputError(path, f"line {lineno}: half size {neg} = {vals[CUBOID_FIELDS.index(neg)]:g} is negative")
        rows.append({"label": parts[7] if len(parts) == 8 else label, "x": vals[0], "y": vals[1], "z": vals[2]})
    df = pd.DataFrame(rows, columns=["label", "x", "y", "z"])
    df.insert(0, "object", np.arange(len(df), dtype=np.int64))
    return df


def assign_truth(meas: pd.DataFrame, objects: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    """`meas` with `gt_object` when every label of the measurements belongs to exactly one true object (then
    every measurement of a label is its object), else unchanged; and a sentence saying which."""
    counts = objects["label"].value_counts()
    labels = sorted(set(meas["label"]))
    ambiguous = [lab for lab in labels if counts.get(lab, 0) != 1]
    if ambiguous:
        what = ", ".join(f"{lab} ({int(counts.get(lab, 0))} true objects)" for lab in ambiguous)
        return meas, f"not assigned: a measurement's object is not known from its label alone ({what})"
    of = dict(zip(objects["label"], objects["object"], strict=True))
    out = meas.copy()
    out["gt_object"] = out["label"].map(of).astype(np.int64)
    return out, "assigned: each label of the measurements has one true object, and every measurement of it is that one"

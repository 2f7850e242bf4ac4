"""Detection logs in the formats people have, read into the canonical table (DETECTION_COLUMNS).

- `yolo-txt`: a folder of per-frame `class x y w h score` files (darknet ids, pixels, top-left
  corner; normalised centre coordinates are recognised when every value is at most 1);
- `cubeslam-txt`: per-frame `x y w h score` with no class column, in 1-based MATLAB pixels;
- `coco-json`: COCO detection results `[{image_id, category_id, bbox: [x, y, w, h], score}]`
  (COCO's sparse 1-based category ids; image_id is the frame index or an image file stem), or a COCO
  file `{categories, annotations}` whose categories name its ids (as detect-ingest's detections.json);
- `table`: CSV or Parquet `stamp,label,score,x1,y1,x2,y2` (or `frame` instead of `stamp`).

A per-frame file is tied to its frame by name: a stem that is a time (`1341847980.722988`) is
matched to the nearest frame time, a stem that starts with an integer (`0003_yolo2_0.15`) is the
frame index. Boxes of frames that do not exist and unknown class ids are dropped and counted.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

from npslam_cli.core.time_sync import nearest
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import read_user_table
from npslam_cli.sources.ingest import DETECTION_COLUMNS, Frame

COCO80 = [
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow",
    "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard",
    "tennis racket", "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard", "cell phone",
    "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors", "teddy bear",
    "hair drier", "toothbrush",
]
_COCO_GAPS = {12, 26, 29, 30, 45, 66, 68, 69, 71, 83}
COCO91 = dict(zip([i for i in range(1, 91) if i not in _COCO_GAPS], COCO80, strict=True))

FORMATS = ("yolo-txt", "cubeslam-txt", "coco-json", "table")
NO_FRAME = "detection for a frame that does not exist"
UNKNOWN_CLASS = "unknown class id"


def read_text(path: Path) -> str:
    """A text file's contents, or one InputError naming it when it holds binary bytes."""
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not a text file (byte {exc.start} is not UTF-8 text)") from exc
    if "\x00" in text:
        raise InputError(path, f"not a text file (a NUL byte at byte {text.index(chr(0))})")
    return text


def class_names(spec: str, fmt: str) -> dict[int, str]:
    """Class id -> name: `coco80` (darknet, 0-based), `coco91` (COCO ids) or a file of one name per line
    (line n is id n, 0-based). COCO JSON uses coco91 unless a file is given."""
    if Path(spec).is_file():
        names = [ln.strip() for ln in read_text(Path(spec)).splitlines() if ln.strip()]
        return dict(enumerate(names))
    if spec == "coco91" or (fmt == "coco-json" and spec == "coco80"):
        return dict(COCO91)
    if spec == "coco80":
        return dict(enumerate(COCO80))
    raise InputError(Path(spec), "class names: not a file, nor coco80 / coco91")


def detect_format(path: Path) -> str:
    """The detection format of a file or folder, from its extension or its first line."""
    if path.is_file():
        if path.suffix.lower() == ".json":
            return "coco-json"
        if path.suffix.lower() in (".csv", ".parquet"):
            return "table"
        raise InputError(path, "unknown detection file type (expected .json, .csv, .parquet or a folder of .txt)")
    for f in sorted(path.glob("*.txt")):
        for line in read_text(f).splitlines():
            if line.strip():
                n = len(line.split())
                if n == 6:
                    return "yolo-txt"
                if n == 5:
                    return "cubeslam-txt"
                raise InputError(f, f"line 1: {n} columns; expected 6 (class x y w h score) or 5 (x y w h score)")
    raise InputError(path, "no detection lines in any .txt file")


def _frame_of_key(keys: list[str], frames: list[Frame], tol: float) -> np.ndarray:
    """Frame index for each file stem / image id (-1 when no frame has it)."""
    stamps = np.array([f.stamp for f in frames])
    order = np.argsort(stamps, kind="stable")
    out = np.full(len(keys), -1, dtype=np.int64)
    for n, k in enumerate(keys):
        if re.fullmatch(r"\d{6,}\.\d+", k):  # a time stamp
            i, dt = nearest(stamps[order], np.array([float(k)]))
            if dt[0] <= tol:
                out[n] = int(order[i[0]])
        elif m := re.match(r"(\d+)", k):
            idx = int(m.group(1))
            if idx < len(frames):
                out[n] = idx
    return out


def _frame_of_stamp(t: np.ndarray, frames: list[Frame], tol: float) -> np.ndarray:
    stamps = np.array([f.stamp for f in frames])
    order = np.argsort(stamps, kind="stable")
    i, dt = nearest(stamps[order], t)
    return np.where(dt <= tol, order[i], -1).astype(np.int64)


def _txt_rows(path: Path, n_cols: int) -> list[tuple[str, int, list[float]]]:
    rows = []
    for f in sorted(path.glob("*.txt")):
        for lineno, line in enumerate(read_text(f).splitlines(), start=1):
            parts = line.replace(",", " ").split()
            if not parts:
                continue
            if len(parts) != n_cols:
                raise InputError(f, f"line {lineno}: {len(parts)} columns, expected {n_cols}")
            try:
                vals = [float(v) for v in parts]
            except ValueError as exc:
                raise InputError(f, f"line {lineno}: not a number ({exc})") from exc
            if not all(math.isfinite(v) for v in vals):
                raise InputError(f, f"line {lineno}: {line.strip()!r} is not all finite numbers (a box needs real pixels)")
            rows.append((f.stem, lineno, vals))
    return rows


def read_detections(path: Path, frames: list[Frame], fmt: str | None, classes: str, label: str, tol: float,
                    width: int, height: int) -> tuple[pd.DataFrame, Counter[str], int, str]:
    """The canonical table, the dropped boxes by reason, the boxes read, and the format used."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "detections not found")
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise InputError(path, f"unknown detection format {fmt!r} (known: {', '.join(FORMATS)})")
    dropped: Counter[str] = Counter()
    if fmt in ("yolo-txt", "cubeslam-txt"):
        rows = _txt_rows(path, 6 if fmt == "yolo-txt" else 5)
        if not rows:
            return pd.DataFrame(columns=DETECTION_COLUMNS), dropped, 0, fmt
        keys = [r[0] for r in rows]
        v = np.array([r[2] for r in rows])
        if fmt == "yolo-txt":
            bad = (v[:, 0] % 1 != 0) | (v[:, 0] < 0) | (v[:, 0] > 2**31)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise InputError(path / f"{rows[k][0]}.txt", f"line {rows[k][1]}: class id {v[k, 0]:g} is not a class "
                                 "index (a whole number from 0)")
            cls, (x, y, w, h), score = v[:, 0].astype(np.int64), v[:, 1:5].T, v[:, 5]
            if np.all(v[:, 1:5] <= 1.0):  # normalised centre coordinates (darknet training format)
                x, y, w, h = (x - w / 2) * width, (y - h / 2) * height, w * width, h * height
            names = class_names(classes, fmt)
            labels = [names.get(int(c)) for c in cls]
        else:
            (x, y, w, h), score = v[:, 0:4].T, v[:, 4]
            x, y = x - 1.0, y - 1.0  # MATLAB 1-based pixels
            labels = [label] * len(v)
        df = pd.DataFrame({"key": keys, "label": labels, "score": score, "x1": x, "y1": y, "x2": x + w, "y2": y + h})
    elif fmt == "coco-json":
        try:
            data = json.loads(read_text(path))
        except json.JSONDecodeError as exc:
            raise InputError(path, f"not valid JSON ({exc})") from exc
        names = class_names(classes, fmt)
        if isinstance(data, dict):
            if data.get("categories") and not Path(classes).is_file():  # the file's own names, unless a file is given
                try:
                    names = {int(c["id"]): str(c["name"]) for c in data["categories"]}
                except (KeyError, TypeError, ValueError) as exc:
                    raise InputError(path, f"categories: each needs an id and a name ({exc})") from exc
            data = data.get("annotations", [])
        recs = []
        for n, d in enumerate(data):
            try:
                bx, by, bw, bh = (float(c) for c in d["bbox"])
                if not all(math.isfinite(v) for v in (bx, by, bw, bh, float(d.get("score", 1.0)))):
                    raise ValueError("bbox and score must be finite numbers")
                recs.append({"key": str(d["image_id"]), "label": names.get(int(d["category_id"])),
                             "score": float(d.get("score", 1.0)), "x1": bx, "y1": by, "x2": bx + bw, "y2": by + bh})
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(path, f"detection {n}: needs image_id, category_id, bbox [x, y, w, h] ({exc})") from exc
        df = pd.DataFrame(recs, columns=["key", "label", "score", "x1", "y1", "x2", "y2"])
    else:
        df = _read_table(path, classes)
    n_read = len(df)
    bad_class = df["label"].isna()
    dropped[UNKNOWN_CLASS] += int(bad_class.sum())
    df = df[~bad_class]
    if "stamp" in df.columns:
        df = df.assign(frame=_frame_of_stamp(df["stamp"].to_numpy(dtype=float), frames, tol))
    elif "frame" not in df.columns:
        df = df.assign(frame=_frame_of_key([str(k) for k in df["key"]], frames, tol))
    df = df.assign(frame=np.where(df["frame"] < len(frames), df["frame"], -1))
    missing = df["frame"] < 0
    dropped[NO_FRAME] += int(missing.sum())
    df = df[~missing]
    bad_score = ~df["score"].between(0.0, 1.0)
    if bad_score.any():
        raise InputError(path, f"detection score {df['score'][bad_score].iloc[0]} is not in [0, 1]")
    df = df.astype({"frame": "int64", "label": str})[DETECTION_COLUMNS]
    return df.sort_values(["frame", "x1", "y1"], kind="stable").reset_index(drop=True), dropped, n_read, fmt


def _read_table(path: Path, classes: str) -> pd.DataFrame:
    df = read_user_table(path)
    need = {"label", "score", "x1", "y1", "x2", "y2"}
    if not need <= set(df.columns) or not ({"stamp", "frame"} & set(df.columns)):
        raise InputError(path, f"columns {', '.join(sorted(need - set(df.columns)) or ['stamp or frame'])} are missing "
                         "(expected stamp,label,score,x1,y1,x2,y2)")
    for c in ("score", "x1", "y1", "x2", "y2", *({"stamp", "frame"} & set(df.columns))):
        if not pd.api.types.is_numeric_dtype(df[c]) or pd.api.types.is_bool_dtype(df[c]):
            raise InputError(path, f"column {c}: expected numbers")
        bad = ~np.isfinite(df[c].to_numpy(dtype=float))
        if bad.any():
            raise InputError(path, f"row {int(np.flatnonzero(bad)[0])}, column {c}: not a finite number")
    if "frame" in df.columns and ((df["frame"] % 1 != 0) | (df["frame"] < 0)).any():
        raise InputError(path, "column frame: expected frame indices (whole numbers from 0)")
    if pd.api.types.is_integer_dtype(df["label"]):
        names = class_names(classes, "table")
        df["label"] = df["label"].map(names)
    out = df[["label", "score", "x1", "y1", "x2", "y2"]].copy()
    if "frame" in df.columns:
        out["frame"] = df["frame"].astype("int64")
    else:
        out["stamp"] = df["stamp"].astype(float)
    return out

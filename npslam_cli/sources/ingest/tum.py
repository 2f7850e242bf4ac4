"""A TUM RGB-D style folder: `rgb.txt`/`depth.txt`, or `rgb/` and `depth/` folders.

Frames come from the colour images. Depth is associated by nearest time within
`sync_tolerance` (the benchmark's `associate.py` rule). Image files named by time
(`1341847980.722988.png`) carry their stamps. Files named by index (`0003_rgb_raw.jpg`, as
CubeSLAM's keyframes) are paired by index and timed at 30 Hz until ground truth with one row
per frame gives their times (detect-ingest does that). 16-bit depth is divided by `depth_scale`.
"""

from __future__ import annotations

import re
import struct
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.errors import InputError
from npslam_cli.sources.ingest import DETECTION_COLUMNS, Frame, Intrinsics, Recording, nearest, parse_intrinsics
from npslam_cli.sources.ingest.detections import read_detections

IMAGE_EXT = (".png", ".jpg", ".jpeg")
DETECTION_CANDIDATES = ("detections", "detections_yolov2", "yolo_txts", "detections.csv", "detections.parquet",
                        "detections.json")
INDEX_RATE_HZ = 30.0


def _list_file(path: Path) -> list[tuple[float, str]]:
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError) as exc:
            raise InputError(path, f"line {lineno}: expected 'timestamp filename'") from exc
    return out


def _folder_images(folder: Path) -> list[tuple[str, Path]]:
    return sorted((p.stem, p) for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT)


def _timed(stem: str) -> float | None:
    return float(stem) if re.fullmatch(r"\d+\.\d+", stem) else None


def _index(stem: str) -> int | None:
    m = re.match(r"(\d+)", stem)
    return int(m.group(1)) if m else None


def load_depth(path: Path, scale: float) -> np.ndarray | None:
    """Depth in meters (float32, 0 = no reading); None when the file is missing or unreadable."""
    if not path.is_file():
        return None
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        return None
    if d.ndim == 3:
        d = d[..., 0]
    out = d.astype(np.float32)
    if d.dtype == np.uint16:
        out /= scale  # in place: the same float32 division, one image less
    return out


def load_rgb(path: Path) -> np.ndarray | None:
    if not path.is_file():
        return None
    if hasattr(cv2, "IMREAD_COLOR_RGB"):  # OpenCV >= 4.10 decodes to RGB: the same pixels, no conversion pass
        return cv2.imread(str(path), cv2.IMREAD_COLOR_RGB)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of an image file: from a PNG's header, else by decoding it; None if unreadable."""
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if img is None else (int(img.shape[1]), int(img.shape[0]))


def _rgb_loader(path: Path) -> Callable[[], np.ndarray | None]:
    return lambda: load_rgb(path)


def _depth_loader(path: Path | None, scale: float) -> Callable[[], np.ndarray | None]:
    return lambda: load_depth(path, scale) if path is not None else None


class TumFolder:
    """Reader of TUM RGB-D style folders."""

    name = "tum"

    def detect(self, path: Path) -> bool:
        return path.is_dir() and ((path / "rgb.txt").is_file() or (path / "rgb").is_dir())

    def _pairs(self, path: Path, cfg: IngestConfig) -> tuple[list[tuple[float, Path, Path | None]], bool]:
        """(stamp, rgb file, depth file or None) per frame, and whether the stamps are real."""
        if (path / "rgb.txt").is_file():
            rgb = [(t, path / f) for t, f in _list_file(path / "rgb.txt")]
            depth = [(t, path / f) for t, f in _list_file(path / "depth.txt")] if (path / "depth.txt").is_file() else []
            timed = True
        else:
            if not (path / "depth").is_dir():
                raise InputError(path, "a TUM folder needs depth.txt or a depth/ folder")
            rgb_files, depth_files = _folder_images(path / "rgb"), _folder_images(path / "depth")
            if not rgb_files:
                raise InputError(path / "rgb", "no colour images (.png, .jpg)")
            if all(_timed(s) is not None for s, _ in rgb_files):
                rgb = [(float(s), p) for s, p in rgb_files]
                depth = [(float(s), p) for s, p in depth_files if _timed(s) is not None]
                timed = True
            elif all(_index(s) is not None for s, _ in rgb_files):
                by_index = {_index(s): p for s, p in depth_files}
                pairs = [(int(_index(s) or 0) / INDEX_RATE_HZ, p, by_index.get(_index(s))) for s, p in rgb_files]
                return sorted(pairs, key=lambda r: r[0]), False
            else:
                raise InputError(path / "rgb", "image names are neither times (1341847980.72.png) nor indices (0003_*.png)")
        rgb.sort()
        depth.sort()
        if not rgb:
            raise InputError(path, "no colour frames")
        dstamps = np.array([t for t, _ in depth])
        out: list[tuple[float, Path, Path | None]] = []
        for t, f in rgb:
            if len(dstamps):
                i, dt = nearest(dstamps, np.array([t]))
                out.append((t, f, depth[int(i[0])][1] if dt[0] <= cfg.sync_tolerance else None))
            else:
                out.append((t, f, None))
        return out, timed

    def read(self, path: Path, cfg: IngestConfig, intrinsics: Intrinsics | None, detections: Path | None) -> Recording:
        pairs, timed = self._pairs(path, cfg)
        scale = cfg.depth_scale
        frames = [Frame(n, t, _rgb_loader(f), _depth_loader(d, scale), f.name) for n, (t, f, d) in enumerate(pairs)]
        intr = intrinsics or parse_intrinsics(None, path)
        if intr is None:
            raise InputError(path, "no camera intrinsics: pass --intrinsics fx,fy,cx,cy (or tum-fr1/2/3, or a YAML file), "
                             "or put intrinsics.yaml in the folder")
        first = next((d for _, _, d in pairs if d is not None and d.is_file()), None)
        size = image_size(first) if first is not None else None
        if size is not None:
            intr = Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, size[0], size[1])
        table, dropped, n_read = recording_detections(path, frames, cfg, intr, detections)
        return Recording(frames, intr, table, None, str(path), dropped, n_read, timed)


def recording_detections(path: Path, frames: list[Frame], cfg: IngestConfig, intr: Intrinsics,
                         detections: Path | None) -> tuple[pd.DataFrame, Counter[str], int]:
    """A folder recording's detection table, dropped boxes and boxes read: from `detections`, else from a
    detection log found in the folder; empty when `ingest.detector` will find the boxes instead."""
    if cfg.detector is not None and detections is None:
        return pd.DataFrame(columns=DETECTION_COLUMNS), Counter(), 0
    det_path = detections
    if det_path is None:
        det_path = next((path / c for c in DETECTION_CANDIDATES if (path / c).exists()), None)
        if det_path is None:
            raise InputError(path, f"no detections found ({', '.join(DETECTION_CANDIDATES)}): pass --detections "
                             "or --detector")
    table, dropped, n_read, _ = read_detections(det_path, frames, cfg.detections_format, cfg.classes, cfg.label,
                                                cfg.sync_tolerance, intr.width, intr.height)
    return table, dropped, n_read

"""detect-ingest: recorded RGB-D frames and 2D detections to object centroid measurements.

A recording reader (one module per format: `tum`, `sevenscenes`, `ros2_mcap`) gives a `Recording`: frames that
load their colour and depth on demand, the camera intrinsics, the detections as one canonical
table, and, when the recording has them, odometry and ground truth. `detector` finds the boxes
itself with an ONNX model when asked; `backproject` turns every detection into a centroid with
open3d; `odometry` adds RGB-D visual odometry.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.core.time_sync import interpolate_poses, nearest  # noqa: F401 (the readers import them from here)
from npslam_cli.errors import InputError

# canonical detection table: one row per box; pixels 0-based, x2/y2 = x1 + w / y1 + h
DETECTION_COLUMNS = ["frame", "label", "score", "x1", "y1", "x2", "y2"]

TUM_INTRINSICS = {"tum-fr1": (517.3, 516.5, 318.6, 255.3), "tum-fr2": (520.9, 521.0, 325.1, 249.7),
                  "tum-fr3": (535.4, 539.2, 320.1, 247.6)}


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera (no distortion), pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 480


@dataclass
class Frame:
    """One RGB-D frame; colour (H, W, 3 uint8 RGB) and depth (H, W float32 meters, 0 = none) load on demand."""

    index: int
    stamp: float
    load_rgb: Callable[[], np.ndarray | None]
    load_depth: Callable[[], np.ndarray | None]
    name: str = ""


@dataclass
class Recording:
    """What a recording reader gives detect-ingest."""

    frames: list[Frame]
    intrinsics: Intrinsics
    detections: pd.DataFrame  # DETECTION_COLUMNS
    odometry: pd.DataFrame | None = None  # pose rows (frame, stamp, x..qw) for every frame, T_odom_cam
    source: str = ""
    dropped: Counter[str] = field(default_factory=Counter)  # reasons found while reading
    n_detections_read: int = 0
    timed: bool = True  # False: frame times are placeholders (index / 30 Hz) until ground truth gives them
    groundtruth: pd.DataFrame | None = None  # the recording's own ground truth (pose rows, T_world_cam), if any
    registered: bool = True  # False: colour and depth images are not registered (boxes need carrying over)


class RecordingReader(Protocol):
    name: str

    def detect(self, path: Path) -> bool:
        """True when `path` is in this reader's format."""
        ...

    def read(self, path: Path, cfg: IngestConfig, intrinsics: Intrinsics | None, detections: Path | None) -> Recording:
        """The recording's frames, intrinsics, detections (and odometry when it has one)."""
        ...


def _registry() -> dict[str, RecordingReader]:
    from npslam_cli.sources.ingest.ros2_mcap import Ros2Mcap
    from npslam_cli.sources.ingest.rosbag import RosBag
    from npslam_cli.sources.ingest.sevenscenes import SevenScenes
    from npslam_cli.sources.ingest.tum import TumFolder

    return {"tum": TumFolder(), "7scenes": SevenScenes(), "ros2-mcap": Ros2Mcap(), "rosbag": RosBag()}


def read_recording(path: Path, cfg: IngestConfig, intrinsics: Intrinsics | None = None,
                   detections: Path | None = None) -> Recording:
    """The recording at `path`, read by `cfg.format` or the first reader that recognises it."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "not found")
    reg = _registry()
    if cfg.format is not None:
        if cfg.format not in reg:
            raise InputError(path, f"unknown recording format {cfg.format!r} (known: {', '.join(reg)})")
        rec = reg[cfg.format].read(path, cfg, intrinsics, detections)
    else:
        found = next((r for r in reg.values() if r.detect(path)), None)
        if found is None:
            raise InputError(path, "not a recording npslam reads (a TUM RGB-D folder, a 7-Scenes sequence folder, a ROS 2 "
                             ".mcap, a ROS 1 .bag or a rosbag2 folder)")
        rec = found.read(path, cfg, intrinsics, detections)
    check_intrinsics(rec.intrinsics, path)  # also the recording's own (a CameraInfo may hold anything)
    return rec


def check_intrinsics(intr: Intrinsics, where: Path | str) -> Intrinsics:
    """Intrinsics a pinhole back-projection can use: finite, positive focal lengths and image size, a
    finite principal point."""
    vals = {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy}
    bad = [k for k, v in vals.items() if not math.isfinite(v)]
    bad += [k for k in ("fx", "fy") if k not in bad and vals[k] <= 0]
    if bad or intr.width <= 0 or intr.height <= 0:
        shown = ", ".join(f"{k}={v:g}" for k, v in vals.items())
        raise InputError(Path(where), f"camera intrinsics {shown} ({intr.width}x{intr.height}): need finite numbers, "
                         "positive focal lengths and image size")
    return intr


def parse_intrinsics(text: str | None, folder: Path | None = None) -> Intrinsics | None:
    """`fx,fy,cx,cy`, a preset name (tum-fr1/2/3), or a YAML/JSON file with fx, fy, cx, cy [, width, height];
    with no text, `intrinsics.yaml` / `intrinsics.json` / `camera.yaml` in the recording's folder."""
    import yaml

    if text is None:
        for name in ("intrinsics.yaml", "intrinsics.json", "camera.yaml"):
            if folder is not None and (folder / name).is_file():
                text = str(folder / name)
                break
        else:
            return None
    if text in TUM_INTRINSICS:
        return Intrinsics(*TUM_INTRINSICS[text])
    p = Path(text)
    if p.is_file():
        try:
            d = yaml.safe_load(p.read_bytes().decode("utf-8"))  # JSON is YAML
            intr = Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                              int(d.get("width", 640)), int(d.get("height", 480)))
        except (yaml.YAMLError, UnicodeDecodeError, KeyError, TypeError, ValueError, OverflowError) as exc:
            raise InputError(p, f"intrinsics need numbers fx, fy, cx, cy ({' '.join(str(exc).split())})") from exc
        return check_intrinsics(intr, p)
    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) != 4 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise InputError(Path(text), "intrinsics: expected fx,fy,cx,cy (finite positive numbers), a preset "
                         f"({', '.join(TUM_INTRINSICS)}) or a YAML/JSON file")
    return Intrinsics(vals[0], vals[1], vals[2], vals[3])


def constant(value: np.ndarray | None) -> Callable[[], np.ndarray | None]:
    """A frame loader that returns an image already in memory."""
    return lambda: value

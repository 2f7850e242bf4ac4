"""Recordings of boxes alone (no depth): a bearing log (core.bearings) from each box's centre ray.

Two readers, found like the RGB-D ones (`ingest.format`, else detected):
- `yolo-boxes`: a folder with per-frame YOLO text files named by the frame's timestamp (`yolo_txts/<t>.txt`, one
  `class x y w h score` per line, x y the top-left corner in pixels: EAO-SLAM's layout) and the list of frames
  (a TUM `rgb.txt`, or `rgb_full_demo.txt`), which must name exactly the files there are.
- `oaslam-json`: OA-SLAM's detections, one JSON list of frames `{"file_name": "<t>.png", "detections": [{"category_id",
  "detection_score", "bbox": [x1, y1, x2, y2]}]}`.
Class ids are `ingest.classes` (default coco80, 0-based). The camera is `--intrinsics` (tum-fr1/2/3 carry the TUM
colour camera's distortion, undone on the box centres with OpenCV). A box's centre noise is `pixel_sigma` and
`box_sigma_fraction` of its diagonal in quadrature, over the focal length: its ray's `bearing_sigma`.
The odometry is the ground truth (`groundtruth`) or the ground truth with drift drawn on it (`drifted:SEED`,
sources.ingest.drift: there are no images to run an odometry on); frames the ground truth does not cover within
`gt_tolerance` are left out, with their boxes.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.core.geometry import POSE_COLUMNS, relative, to_matrices
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog, read_tum
from npslam_cli.sources.ingest import TUM_INTRINSICS, Intrinsics, interpolate_poses, nearest, parse_intrinsics

TUM_DISTORTION = {"tum-fr1": (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
                  "tum-fr2": (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)}
FRAME_LISTS = ("rgb.txt", "rgb_full_demo.txt")
BOX_FORMATS = ("yolo-boxes", "oaslam-json")
# the ground truth as odometry does not drift (motion capture, about 1 mm a pose): stated as a random walk of 1e-4 m
# and rad a step, at most about 5 mm over a long log
GT_STEP_SIGMA = 1e-4


def groundtruth_step_sigmas(cfg: IngestConfig) -> tuple[float, float]:
    """The stated odometry noise of a log whose odometry is the ground truth: exact (`GT_STEP_SIGMA`), unless
    `ingest.odom_sigma_*` is set."""
    def stated(name: str) -> float:
        return float(getattr(cfg, name)) if name in cfg.model_fields_set else GT_STEP_SIGMA

    return stated("odom_sigma_xy"), stated("odom_sigma_theta")


def box_format(path: Path) -> str | None:
    """`yolo-boxes`, `oaslam-json` or None (not a recording of boxes alone, or one with depth images: a TUM folder)."""
    path = Path(path)
    if path.is_dir() and (path / "yolo_txts").is_dir() and not (path / "depth.txt").exists() \
            and not (path / "depth").is_dir():  # with depth images it is an RGB-D folder (ingest.format=yolo-boxes: not)
        return "yolo-boxes"
    files = [path] if path.is_file() else sorted(path.glob("detections*.json")) if path.is_dir() else []
    for f in files:
        with f.open("rb") as fh:
            head = fh.read(400)  # the start of a list of frames, not the whole file
        if f.suffix == ".json" and head.lstrip()[:1] == b"[" and b'"file_name"' in head:
            return "oaslam-json"
    return None


def _frame_list(folder: Path) -> tuple[Path, list[str]]:
    for name in FRAME_LISTS:
        f = folder / name
        if f.is_file():
            stamps = [ln.split()[0] for ln in f.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
            return f, stamps
    raise InputError(folder, f"no list of frames ({' or '.join(FRAME_LISTS)}) beside yolo_txts/")


def read_yolo_boxes(folder: Path, names: dict[int, str]) -> tuple[list[float], pd.DataFrame]:
    """Frame times and the boxes (frame, label, score, x1, y1, x2, y2) of a `yolo-boxes` folder."""
    lst, stamps = _frame_list(folder)
    if not stamps:
        raise InputError(lst, "lists no frames (expected 'timestamp filename' rows)")
    files = {p.stem: p for p in (folder / "yolo_txts").glob("*.txt")}
    extra = sorted(set(files) - set(stamps))
    if extra:
        raise InputError(files[extra[0]], f"a box file for a frame {lst.name} does not list ({len(extra)} such files)")
    rows: list[tuple[Any, ...]] = []
    for k, t in enumerate(stamps):
        f = files.get(t)
        if f is None:
            raise InputError(lst, f"row {k + 1}: frame {t} has no box file yolo_txts/{t}.txt")
        for n, line in enumerate(f.read_text().splitlines(), start=1):
            parts = line.split()
            if not parts:
                continue
            try:
                c, x, y, w, h, s = int(parts[0]), *(float(v) for v in parts[1:6])
            except (ValueError, TypeError):
                raise InputError(f, f"row {n}: expected 'class x y w h score'") from None
            rows.append((k, _name(names, c, f, n), s, x, y, x + w, y + h, f, n))
    return [float(t) for t in stamps], pd.DataFrame(rows, columns=["frame", "label", "score", "x1", "y1", "x2", "y2",
                                                                   "file", "row"])


def read_oaslam_json(path: Path, names: dict[int, str]) -> tuple[list[float], pd.DataFrame]:
    """Frame times and boxes of OA-SLAM's detection JSON."""
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not JSON ({exc})") from None
    stamps: list[float] = []
    rows: list[tuple[Any, ...]] = []
    for k, entry in enumerate(data if isinstance(data, list) else []):
        try:
            stamps.append(float(Path(str(entry["file_name"])).stem))
            for n, d in enumerate(entry["detections"]):
                x1, y1, x2, y2 = (float(v) for v in d["bbox"])
                rows.append((k, _name(names, int(d["category_id"]), path, k), float(d["detection_score"]),
                             x1, y1, x2, y2, path, f"{k} (frame {entry['file_name']}), detection {n}"))
        except (KeyError, TypeError, ValueError):
            raise InputError(path, f"entry {k}: expected file_name (a timestamp) and detections with category_id, "
                             "detection_score and bbox [x1, y1, x2, y2]") from None
    if not stamps:
        raise InputError(path, "no frames (expected a JSON list of {file_name, detections})")
    if any(b <= a for a, b in zip(stamps, stamps[1:], strict=False)):
        k = next(i for i, (a, b) in enumerate(zip(stamps, stamps[1:], strict=False)) if b <= a)
        raise InputError(path, f"entry {k + 1}: frame times must increase")
    return stamps, pd.DataFrame(rows, columns=["frame", "label", "score", "x1", "y1", "x2", "y2", "file", "row"])


def _name(names: dict[int, str], c: int, f: Path, row: Any) -> str:
    if c not in names:
        raise InputError(f, f"row {row}: class id {c} is not one of the {len(names)} class names")
    return names[c]


def check_boxes(boxes: pd.DataFrame, intr: Intrinsics) -> tuple[pd.DataFrame, int]:
    """Boxes as the image allows: a zero-size box, or one with no pixel in the image, is an error naming its file
    and row; a box partly outside is clipped to the image (their count returned)."""
    x1, y1, x2, y2 = (boxes[c].to_numpy(dtype=float) for c in ("x1", "y1", "x2", "y2"))
    finite = np.isfinite(x1) & np.isfinite(y1) & np.isfinite(x2) & np.isfinite(y2)
    for bad, what in ((~finite, "a box corner that is not a finite number"), (finite & ((x2 <= x1) | (y2 <= y1)),
                      "a zero-size box"), (finite & ((x2 <= 0) | (y2 <= 0) | (x1 >= intr.width) | (y1 >= intr.height)),
                      f"a box outside the {intr.width}x{intr.height} image")):
        if bad.any():
            r = boxes.iloc[int(np.flatnonzero(bad)[0])]
            raise InputError(r["file"], f"row {r['row']}: {what} ({r['x1']:g}, {r['y1']:g}, {r['x2']:g}, {r['y2']:g})")
    out = boxes.copy()
    out["x1"], out["x2"] = np.clip(x1, 0, intr.width), np.clip(x2, 0, intr.width)
    out["y1"], out["y2"] = np.clip(y1, 0, intr.height), np.clip(y2, 0, intr.height)
    clipped = int(((out["x1"] != x1) | (out["x2"] != x2) | (out["y1"] != y1) | (out["y2"] != y2)).sum())
    return out, clipped


def box_rays(boxes: pd.DataFrame, intr: Intrinsics, distortion: tuple[float, ...] | None, cfg: IngestConfig
             ) -> tuple[np.ndarray, np.ndarray]:
    """Each box centre's unit ray in the camera's optical frame (z forward, x right, y down) and its sigma (rad)."""
    u = 0.5 * (boxes["x1"].to_numpy(dtype=float) + boxes["x2"].to_numpy(dtype=float))
    v = 0.5 * (boxes["y1"].to_numpy(dtype=float) + boxes["y2"].to_numpy(dtype=float))
    if distortion is not None and len(u):
        import cv2

        K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1.0]])
        xy = cv2.undistortPoints(np.column_stack([u, v]).reshape(-1, 1, 2), K, np.array(distortion)).reshape(-1, 2)
    else:
        xy = np.column_stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy])
    ray = np.column_stack([np.asarray(xy, dtype=float), np.ones(len(xy))])
    ray = ray / np.linalg.norm(ray, axis=1)[:, None]
    diag = np.hypot(boxes["x2"].to_numpy(dtype=float) - boxes["x1"], boxes["y2"].to_numpy(dtype=float) - boxes["y1"])
    sigma_px = np.hypot(cfg.pixel_sigma, cfg.box_sigma_fraction * diag)
    return ray, np.maximum(sigma_px, 0.5) / math.sqrt(intr.fx * intr.fy)


def step_sigmas(truth: np.ndarray, odom: np.ndarray) -> tuple[float, float]:
    """The odometry's error per step against the truth: translation and rotation sigmas (per axis, RMS)."""
    if len(truth) < 2:
        return 0.02, 0.02
    E = np.linalg.inv(relative(to_matrices(truth))) @ relative(to_matrices(odom))
    ang = np.arccos(np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    tr = float(np.sqrt(np.mean(E[:, :3, 3] ** 2)))
    return max(tr, 1e-5), max(float(np.sqrt(np.mean(ang**2) / 3.0)), 1e-5)


def ingest_boxes(path: Path, fmt: str, cfg: IngestConfig, intrinsics: str | None, groundtruth: Path | None
                 ) -> tuple[MeasurementLog, dict[str, Any]]:
    """A bearing log from a recording of boxes alone (module docstring) and its summary."""
    from npslam_cli.sources.ingest.detections import class_names
    from npslam_cli.sources.ingest.drift import drifted

    folder = path if path.is_dir() else path.parent
    if intrinsics is None:
        raise InputError(path, "a recording of boxes alone needs the camera: pass --intrinsics (fx,fy,cx,cy, "
                         "tum-fr1/2/3 or a file)")
    intr = parse_intrinsics(intrinsics, folder)
    assert intr is not None
    names = class_names(cfg.classes, "table")
    if fmt == "yolo-boxes":
        stamps, boxes = read_yolo_boxes(path, names)
    else:
        f = path if path.is_file() else sorted(path.glob("detections*.json"))[0]
        stamps, boxes = read_oaslam_json(f, names)
    boxes, clipped = check_boxes(boxes, intr)
    gt_file = groundtruth or (folder / "groundtruth.txt" if (folder / "groundtruth.txt").is_file() else None)
    if gt_file is None:
        raise InputError(path, "a recording of boxes alone needs its ground truth (--groundtruth): the odometry is "
                         "made from it")
    t = np.asarray(stamps)
    truth = read_tum(Path(gt_file)).sort_values("stamp", kind="stable").drop_duplicates("stamp")  # (fr2/desk repeats one)
    gt_poses, ok = interpolate_poses(truth.reset_index(drop=True), t, cfg.gt_tolerance)
    _, gap = nearest(truth["stamp"].to_numpy(dtype=float), t)
    frames = np.flatnonzero(ok & (gap <= cfg.sync_tolerance))  # not across the motion capture's gaps
    if len(frames) < 2:
        raise InputError(Path(gt_file), f"the ground truth covers {len(frames)} of the {len(t)} frames")
    gt = pd.DataFrame(gt_poses[frames], columns=POSE_COLUMNS)
    gt.insert(0, "stamp", t[frames])
    gt.insert(0, "frame", frames.astype(np.int64))
    choice = cfg.odometry or "groundtruth"
    if choice == "groundtruth":
        odom = gt.copy()
    elif choice.startswith("drifted:") and choice.split(":", 1)[1].isdigit():
        odom = drifted(gt, cfg.drift_end, int(choice.split(":", 1)[1]))
    else:
        raise InputError(path, f"--odometry {choice}: a recording of boxes alone has groundtruth or drifted:SEED")
    keep = np.isin(boxes["frame"].to_numpy(), frames)
    dropped = Counter({"no ground truth at the frame": int((~keep).sum())})
    boxes = boxes.loc[keep & (boxes["score"].to_numpy() >= cfg.min_score)].reset_index(drop=True)
    dropped["score below ingest.min_score"] = int(keep.sum()) - len(boxes)
    if not len(boxes):
        raise InputError(path, f"no box gave a measurement ({', '.join(f'{k}: {v}' for k, v in dropped.items() if v) or 'no boxes'})")
    ray, sig = box_rays(boxes, intr, TUM_DISTORTION.get(intrinsics), cfg)
    meas = pd.DataFrame({"det": np.arange(len(boxes), dtype=np.int64), "frame": boxes["frame"].to_numpy(np.int64),
                         "stamp": t[boxes["frame"].to_numpy(np.int64)], "label": boxes["label"].astype(str),
                         "score": boxes["score"].to_numpy(float), "x": ray[:, 0], "y": ray[:, 1], "z": ray[:, 2],
                         "kind": "bearing", "bearing_sigma": sig,
                         **{c: boxes[c].to_numpy(float) for c in ("x1", "y1", "x2", "y2")}})
    s_xy, s_th = step_sigmas(gt[POSE_COLUMNS].to_numpy(float), odom[POSE_COLUMNS].to_numpy(float)) \
        if choice != "groundtruth" else groundtruth_step_sigmas(cfg)
    dataset = {"planar": False, "classes": sorted(set(meas["label"])), "measurement": "bearing",
               "frame_id": "camera_color_optical_frame", "source": str(path),
               "camera": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width,
                          "height": intr.height},
               "noise": {"odom_sigma_xy": s_xy, "odom_sigma_theta": s_th, "pixel_sigma": cfg.pixel_sigma},
               "sensor": {"max_range": 5.0, "fov_deg": float(np.degrees(2 * np.arctan(intr.width / (2 * intr.fx))))}}
    log = MeasurementLog(meas, odom.reset_index(drop=True), dataset, gt.reset_index(drop=True), None)
    end = float(np.linalg.norm(odom[["x", "y", "z"]].to_numpy()[-1] - gt[["x", "y", "z"]].to_numpy()[-1]))
    summary = {"format": fmt, "frames": len(t), "frames_with_detections": int(meas["frame"].nunique()),
               "detections_in": int(len(keep)), "measurements_out": len(meas), "ground_truth_frames": len(frames),
               "measurement": "bearing", "clipped_boxes": clipped, "dropped": {k: v for k, v in dropped.items() if v},
               "odometry": choice, "odometry_end_drift_m": round(end, 4), "odometry_step_sigmas": [s_xy, s_th],
               "intrinsics": intrinsics if intrinsics in TUM_INTRINSICS else [intr.fx, intr.fy, intr.cx, intr.cy],
               "classes": dataset["classes"]}
    return log, summary

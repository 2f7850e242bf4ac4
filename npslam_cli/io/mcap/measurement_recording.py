"""measurements.mcap (`write_measurement_mcap`): the odometry, /tf, each frame's detections as
markers in the sensor frame, and for detect-ingest the colour and depth images, CameraInfo, the
point cloud of each box and the boxes as image annotations (`FrameMedia`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.io import cdr
from npslam_cli.io.artifacts import MeasurementLog
from npslam_cli.io.mcap.frames import ODOM, ODOM_GROUND_TRUTH, _static, ground_truth_edge, recording_span, sensor_frame
from npslam_cli.io.mcap.markers import _IDENTITY, SPHERE, TEXT, object_markers, path_message
from npslam_cli.io.mcap.messages import ANNOTATIONS, MARKERS, PATH, TF
from npslam_cli.io.mcap.writer import Writer, _ns
from npslam_cli.reporting.palette import class_color


class Pinhole(NamedTuple):
    """The colour camera's pinhole model (pixels) and image size, for sensor_msgs/CameraInfo."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@dataclass
class FrameMedia:
    """What detect-ingest adds per frame: the colour image (JPEG) with its boxes, the objects' clouds, and the
    depth image (uint16 millimetres, 0 = no reading, registered to the colour image) with the camera model."""

    jpeg: bytes | None
    boxes: list[tuple[int, float, float, float, float, str]]  # det, x1, y1, x2, y2, label
    points: np.ndarray  # (P, 3) camera frame
    point_ids: np.ndarray  # (P,) detection of each point
    depth: np.ndarray | None = None  # (H, W) uint16 mm
    camera: Pinhole | None = None


COLOR_TOPIC, COLOR_INFO = "/camera/color/image/compressed", "/camera/color/camera_info"


DEPTH_TOPIC, DEPTH_INFO = "/camera/aligned_depth_to_color/image_raw", "/camera/aligned_depth_to_color/camera_info"


BOXES_TOPIC, ANNOTATIONS_TOPIC = "/camera/color/detections", "/camera/color/annotations"


def _image_markers(frame_id: str, st: dict[str, int], boxes: list[tuple[int, float, float, float, float, str]],
                   classes: list[str]) -> list[dict[str, Any]]:
    """One visualization_msgs/ImageMarker POLYGON per box (Foxglove and RViz draw them on the image)."""
    out = []
    for det, x1, y1, x2, y2, label in boxes:
        r, g, b = class_color(classes, label)
        pts = [{"x": float(x), "y": float(y), "z": 0.0} for x, y in ((x1, y1), (x2, y1), (x2, y2), (x1, y2))]
        out.append({"header": {"stamp": st, "frame_id": frame_id}, "ns": label, "id": int(det), "type": 3, "action": 0,
                    "position": {"x": 0.0, "y": 0.0, "z": 0.0}, "scale": 2.0,
                    "outline_color": {"r": r, "g": g, "b": b, "a": 1.0}, "filled": 0,
                    "fill_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}, "lifetime": {"sec": 0, "nanosec": 0},
                    "points": pts, "outline_colors": []})
    return out


def _annotations(st: dict[str, int], boxes: list[tuple[int, float, float, float, float, str]], scores: dict[int, float],
                 classes: list[str]) -> dict[str, Any]:
    """foxglove_msgs/ImageAnnotations of a frame: a LINE_LOOP per box and its class and score as text above it."""
    points, texts = [], []
    for det, x1, y1, x2, y2, label in boxes:
        r, g, b = class_color(classes, label)
        rgba = {"r": r, "g": g, "b": b, "a": 1.0}
        meta = [{"key": "det", "value": str(det)}, {"key": "class", "value": label}]
        points.append({"timestamp": st, "type": 2, "outline_color": rgba, "outline_colors": [], "thickness": 2.0,
                       "fill_color": {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}, "metadata": meta,
                       "points": [{"x": float(x), "y": float(y)} for x, y in ((x1, y1), (x2, y1), (x2, y2), (x1, y2))]})
        texts.append({"timestamp": st, "position": {"x": float(x1), "y": float(y1)},
                      "text": f"{label} {scores.get(det, float('nan')):.2f}", "font_size": 14.0,
                      "text_color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "background_color": {**rgba, "a": 0.6},
                      "metadata": meta})
    return {"timestamp": st, "circles": [], "points": points, "texts": texts, "metadata": []}


def _camera_info(header: dict[str, Any], cam: Pinhole) -> dict[str, Any]:
    """sensor_msgs/CameraInfo of a pinhole camera without distortion."""
    return {"header": header, "height": int(cam.height), "width": int(cam.width), "distortion_model": "plumb_bob",
            "d": [0.0] * 5, "k": [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0],
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def _depth_image(header: dict[str, Any], depth: np.ndarray) -> dict[str, Any]:
    """sensor_msgs/Image 16UC1 (millimetres, REP 118), little-endian."""
    d = np.ascontiguousarray(depth, dtype="<u2")
    return {"header": header, "height": int(d.shape[0]), "width": int(d.shape[1]), "encoding": "16UC1",
            "is_bigendian": 0, "step": int(d.shape[1]) * 2, "data": d.tobytes()}


def _cloud(frame_id: str, st: dict[str, int], points: np.ndarray, ids: np.ndarray) -> dict[str, Any]:
    """sensor_msgs/PointCloud2 with float32 x, y, z and the detection id as `intensity`."""
    data = np.column_stack([points.astype(np.float32), ids.astype(np.float32)]).astype("<f4")
    fields = [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate(("x", "y", "z", "intensity"))]
    return {"header": {"stamp": st, "frame_id": frame_id}, "height": 1, "width": len(data), "fields": fields,
            "is_bigendian": False, "point_step": 16, "row_step": 16 * len(data), "data": data.tobytes(), "is_dense": True}


def _detection_markers(dets: pd.DataFrame | None, sensor: bytes, sec: int, nsec: int, classes: list[str]) -> bytes:
    """MarkerArray of one frame's detections in the sensor frame: a sphere (alpha = score) and a label each."""
    if dets is None:
        return cdr.marker_array(0).bytes()
    c = cdr.marker_array(2 * len(dets))
    xyz = dets[["x", "y", "z"]].to_numpy(dtype=float).tolist()
    for (x, y, z), d, lab, sc in zip(xyz, dets["det"].tolist(), dets["label"].astype(str).tolist(),
                                     dets["score"].to_numpy(dtype=float).tolist(), strict=True):
        r, g, b = class_color(classes, lab)
        cdr.marker(c, sensor, sec, nsec, b"detections", int(d), SPHERE, 0, (x, y, z, *_IDENTITY), (0.15, 0.15, 0.15),
                   (r, g, b, max(sc, 0.2)))
        cdr.marker(c, sensor, sec, nsec, b"detection_labels", int(d), TEXT, 0, (x, y, z + 0.2, *_IDENTITY),
                   (0.12, 0.12, 0.12), (1.0, 1.0, 1.0, 0.9), f"{lab} {sc:.2f}".encode())
    return c.bytes()


def _write_media(w: Writer, fm: FrameMedia, fid: str, sec: int, nsec: int, t: int, scores: dict[int, float],
                 classes: list[str]) -> None:
    st = {"sec": sec, "nanosec": nsec}
    header = {"stamp": st, "frame_id": fid}
    if fm.jpeg is not None:
        w.write(COLOR_TOPIC, "sensor_msgs/msg/CompressedImage", {"header": header, "format": "jpeg", "data": fm.jpeg}, t)
    if fm.camera is not None:
        w.write(COLOR_INFO, "sensor_msgs/msg/CameraInfo", _camera_info(header, fm.camera), t)
    if fm.depth is not None:
        w.write(DEPTH_TOPIC, "sensor_msgs/msg/Image", _depth_image(header, fm.depth), t)
        if fm.camera is not None:
            w.write(DEPTH_INFO, "sensor_msgs/msg/CameraInfo", _camera_info(header, fm.camera), t)
    for mk in _image_markers(fid, st, fm.boxes, classes):
        w.write(BOXES_TOPIC, "visualization_msgs/msg/ImageMarker", mk, t)
    w.write(ANNOTATIONS_TOPIC, ANNOTATIONS, _annotations(st, fm.boxes, scores, classes), t)
    w.write("/detections/points", "sensor_msgs/msg/PointCloud2", _cloud(fid, st, fm.points, fm.point_ids), t)


def write_measurement_mcap(log: MeasurementLog, path: Path, media: Mapping[int, FrameMedia] | None = None,
                           gt_alignment: np.ndarray | None = None) -> None:
    """The measurement log as ROS 2 messages: /odom, /tf (odom -> sensor), /detections (markers in the sensor
    frame); with `media` (detect-ingest) per frame also the JPEG image, CameraInfo, the 16UC1 depth image,
    ImageMarker boxes, foxglove_msgs/ImageAnnotations (boxes with class and score) and /detections/points
    (PointCloud2); the ground truth's path and objects at the last stamp in frame odom/ground_truth, tied to
    odom on /tf_static by the inverse of `gt_alignment` (the 4x4 taking the odometry's frame to the ground
    truth's). The root is odom, so that a map.mcap opened beside it adds map -> odom without a conflict."""
    sensor = sensor_frame(log)
    sensor_b = sensor.encode()
    classes = list(log.dataset["classes"])
    m = log.measurements
    order = np.argsort(m["frame"].to_numpy(), kind="stable")
    sorted_m = m.iloc[order]
    frames_of = sorted_m["frame"].to_numpy()
    scores = dict(zip(m["det"].astype(int).tolist(), m["score"].astype(float).tolist(), strict=True))
    t0, t1 = recording_span(log)
    has_gt = log.gt_poses is not None or log.gt_objects is not None
    with open(path, "wb") as f:
        w = Writer(f)
        if has_gt:
            w.raw("/tf_static", TF, _static(*cdr.stamp(t0), [ground_truth_edge(gt_alignment, ODOM_GROUND_TRUTH, ODOM)]),
                  _ns(t0))
        odo = log.odometry
        for frame, stamp, pose in zip(odo["frame"].tolist(), odo["stamp"].to_numpy(dtype=float).tolist(),
                                      odo[POSE_COLUMNS].to_numpy(dtype=float).tolist(), strict=True):
            t = _ns(stamp)
            sec, nsec = cdr.stamp(stamp)
            w.raw("/odom", "nav_msgs/msg/Odometry", cdr.odometry(sec, nsec, b"odom", sensor_b, tuple(pose)), t)
            w.raw("/tf", TF, cdr.tf_message(sec, nsec, b"odom", sensor_b, tuple(pose)), t)
            lo, hi = np.searchsorted(frames_of, frame, "left"), np.searchsorted(frames_of, frame, "right")
            w.raw("/detections", MARKERS, _detection_markers(sorted_m.iloc[lo:hi] if hi > lo else None, sensor_b, sec, nsec,
                                                             classes), t)
            fm = media.get(int(frame)) if media is not None else None
            if fm is not None:
                _write_media(w, fm, sensor, sec, nsec, t, scores, classes)
        if log.gt_poses is not None:
            w.raw("/ground_truth/path", PATH, path_message(log.gt_poses, ODOM_GROUND_TRUTH), _ns(t1))
        if log.gt_objects is not None:
            w.raw("/ground_truth/objects", MARKERS, object_markers(log.gt_objects, classes, t1, ODOM_GROUND_TRUTH), _ns(t1))
        w.finish()

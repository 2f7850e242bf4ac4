"""ROS 2 messages in MCAP (mcap-ros2-support), so Foxglove, RViz, `ros2 bag` or rosbags replay them.

Written: `measurements.mcap` (odometry, /tf, detections as markers in the sensor frame) and the
map of an optimize run (objects as labelled markers and the trajectory, one log time per
iteration so a user can scrub through the optimization).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from mcap_ros2.writer import Writer

from npslam_cli.artifacts import MapResult, MeasurementLog
from npslam_cli.palette import class_color

_SEP = "=" * 80


# vision_msgs (ROS 2 Humble, 4.x) is not in rosbags' typestore: its definitions, as upstream has them
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}


@cache
def typestore() -> Any:
    """rosbags' ROS 2 Humble typestore with vision_msgs registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


@cache
def msgdef(name: str) -> str:
    """The ROS 2 definition text of a standard message, as an MCAP ros2msg schema needs it."""
    text: str = typestore().generate_msgdef(name)[0]
    # rosbags writes the ROS 1 builtins `time`/`duration`; ROS 2 spells them as messages.
    text = re.sub(r"^time(\[\])? ", r"builtin_interfaces/Time\1 ", text, flags=re.M)
    text = re.sub(r"^duration(\[\])? ", r"builtin_interfaces/Duration\1 ", text, flags=re.M)
    text += f"\n{_SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    text += f"{_SEP}\nMSG: builtin_interfaces/Duration\nint32 sec\nuint32 nanosec\n"
    return text


def _stamp(t: float) -> dict[str, int]:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _pose(row: np.ndarray) -> dict[str, Any]:
    return {"position": {"x": float(row[0]), "y": float(row[1]), "z": float(row[2])},
            "orientation": {"x": float(row[3]), "y": float(row[4]), "z": float(row[5]), "w": float(row[6])}}


def _marker(frame_id: str, stamp: dict[str, int], ns: str, mid: int, mtype: int, xyz: np.ndarray,
            scale: float, rgb: tuple[float, float, float], text: str = "", alpha: float = 0.9) -> dict[str, Any]:
    return {
        "header": {"stamp": stamp, "frame_id": frame_id}, "ns": ns, "id": mid, "type": mtype, "action": 0,
        "pose": {"position": {"x": float(xyz[0]), "y": float(xyz[1]), "z": float(xyz[2])},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "scale": {"x": scale, "y": scale, "z": scale},
        "color": {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": alpha},
        "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "text": text,
    }


SPHERE, TEXT, DELETEALL = 2, 9, 3


def object_markers(objects: pd.DataFrame, classes: list[str], stamp: dict[str, int],
                   frame_id: str = "map") -> dict[str, Any]:
    """A SPHERE and a TEXT_VIEW_FACING label per object (after a DELETEALL, so old ones vanish)."""
    markers: list[dict[str, Any]] = [{**_marker(frame_id, stamp, "objects", 0, SPHERE, np.zeros(3), 0.1, (0, 0, 0)),
                                      "action": DELETEALL}]
    for row in objects.itertuples(index=False):
        xyz = np.array([row.x, row.y, row.z])
        rgb = class_color(classes, str(row.label))
        markers.append(_marker(frame_id, stamp, "objects", int(row.object), SPHERE, xyz, 0.3, rgb))
        markers.append(_marker(frame_id, stamp, "labels", int(row.object), TEXT, xyz + [0, 0, 0.35], 0.25,
                               (1.0, 1.0, 1.0), f"{row.label} #{int(row.object)}"))
    return {"markers": markers}


def _path(poses: pd.DataFrame, frame_id: str) -> dict[str, Any]:
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    return {"header": {"stamp": _stamp(float(poses["stamp"].iloc[-1])), "frame_id": frame_id},
            "poses": [{"header": {"stamp": _stamp(float(s)), "frame_id": frame_id}, "pose": _pose(r)}
                      for s, r in zip(poses["stamp"].to_numpy(), poses[cols].to_numpy(), strict=True)]}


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


def _cloud(frame_id: str, st: dict[str, int], points: np.ndarray, ids: np.ndarray) -> dict[str, Any]:
    """sensor_msgs/PointCloud2 with float32 x, y, z and the detection id as `intensity`."""
    data = np.column_stack([points.astype(np.float32), ids.astype(np.float32)]).astype("<f4")
    fields = [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate(("x", "y", "z", "intensity"))]
    return {"header": {"stamp": st, "frame_id": frame_id}, "height": 1, "width": len(data), "fields": fields,
            "is_bigendian": False, "point_step": 16, "row_step": 16 * len(data), "data": data.tobytes(), "is_dense": True}


@dataclass
class FrameMedia:
    """What detect-ingest adds per frame: the colour image (JPEG) with its boxes, and the objects' clouds."""

    jpeg: bytes | None
    boxes: list[tuple[int, float, float, float, float, str]]  # det, x1, y1, x2, y2, label
    points: np.ndarray  # (P, 3) camera frame
    point_ids: np.ndarray  # (P,) detection of each point


def write_measurement_mcap(log: MeasurementLog, path: Path, media: dict[int, FrameMedia] | None = None) -> None:
    """The measurement log as ROS 2 messages: /odom, /tf, /detections (markers in the sensor frame);
    with `media` (detect-ingest) also /camera/color/image/compressed, /camera/color/detections
    (ImageMarker boxes) and /detections/points (PointCloud2)."""
    sensor = str(log.dataset.get("frame_id", "base_link"))
    classes = list(log.dataset["classes"])
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    with open(path, "wb") as f:
        w = Writer(f)
        s_odom = w.register_msgdef("nav_msgs/msg/Odometry", msgdef("nav_msgs/msg/Odometry"))
        s_tf = w.register_msgdef("tf2_msgs/msg/TFMessage", msgdef("tf2_msgs/msg/TFMessage"))
        s_mk = w.register_msgdef("visualization_msgs/msg/MarkerArray", msgdef("visualization_msgs/msg/MarkerArray"))
        s_path = w.register_msgdef("nav_msgs/msg/Path", msgdef("nav_msgs/msg/Path"))
        if media is not None:
            s_img = w.register_msgdef("sensor_msgs/msg/CompressedImage", msgdef("sensor_msgs/msg/CompressedImage"))
            s_box = w.register_msgdef("visualization_msgs/msg/ImageMarker", msgdef("visualization_msgs/msg/ImageMarker"))
            s_pc = w.register_msgdef("sensor_msgs/msg/PointCloud2", msgdef("sensor_msgs/msg/PointCloud2"))
        by_frame = dict(tuple(log.measurements.groupby("frame")))
        zero6 = [0.0] * 36
        for frame, stamp, *pose in log.odometry[["frame", "stamp", *cols]].itertuples(index=False):
            t = int(round(stamp * 1e9))
            st = _stamp(stamp)
            p = _pose(np.array(pose))
            w.write_message("/odom", s_odom, {
                "header": {"stamp": st, "frame_id": "odom"}, "child_frame_id": sensor,
                "pose": {"pose": p, "covariance": zero6},
                "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                          "covariance": zero6}}, log_time=t, publish_time=t)
            w.write_message("/tf", s_tf, {"transforms": [{
                "header": {"stamp": st, "frame_id": "odom"}, "child_frame_id": sensor,
                "transform": {"translation": p["position"], "rotation": p["orientation"]}}]}, log_time=t, publish_time=t)
            dets = by_frame.get(frame)
            markers = []
            if dets is not None:
                for d in dets.itertuples(index=False):
                    xyz = np.array([d.x, d.y, d.z])
                    markers.append(_marker(sensor, st, "detections", int(d.det), SPHERE, xyz, 0.15,
                                           class_color(classes, str(d.label)), alpha=float(max(d.score, 0.2))))
                    markers.append(_marker(sensor, st, "detection_labels", int(d.det), TEXT, xyz + [0, 0, 0.2], 0.12,
                                           (1.0, 1.0, 1.0), f"{d.label} {d.score:.2f}"))
            w.write_message("/detections", s_mk, {"markers": markers}, log_time=t, publish_time=t)
            fm = media.get(int(frame)) if media is not None else None
            if fm is not None:
                if fm.jpeg is not None:
                    w.write_message("/camera/color/image/compressed", s_img, {
                        "header": {"stamp": st, "frame_id": sensor}, "format": "jpeg", "data": fm.jpeg},
                        log_time=t, publish_time=t)
                for mk in _image_markers(sensor, st, fm.boxes, classes):
                    w.write_message("/camera/color/detections", s_box, mk, log_time=t, publish_time=t)
                w.write_message("/detections/points", s_pc, _cloud(sensor, st, fm.points, fm.point_ids),
                                log_time=t, publish_time=t)
        if log.gt_poses is not None:
            t_end = int(round(float(log.odometry["stamp"].iloc[-1]) * 1e9))
            w.write_message("/ground_truth/path", s_path, _path(log.gt_poses, "map"), log_time=t_end, publish_time=t_end)
            if log.gt_objects is not None:
                w.write_message("/ground_truth/objects", s_mk, object_markers(log.gt_objects, classes, _stamp(0.0)),
                                log_time=t_end, publish_time=t_end)
        w.finish()


def _map_messages(w: Writer, s_mk: Any, s_path: Any, result: MapResult, classes: list[str], prefix: str = "") -> None:
    """`{prefix}/objects` once per iteration (log time = iteration seconds) and after the last,
    then `{prefix}/trajectory` (the final path)."""
    its = result.iteration_objects
    last = 0
    if its is not None:
        for it, objs in its.groupby("iteration"):
            t = int(it) * 1_000_000_000
            w.write_message(f"{prefix}/objects", s_mk, object_markers(objs, classes, _stamp(float(it))),
                            log_time=t, publish_time=t)
            last = t
    final = last + 1_000_000_000
    w.write_message(f"{prefix}/objects", s_mk, object_markers(result.objects, classes, _stamp(final / 1e9)),
                    log_time=final, publish_time=final)
    w.write_message(f"{prefix}/trajectory", s_path, _path(result.poses, "map"), log_time=final, publish_time=final)


def _map_schemas(w: Writer) -> tuple[Any, Any]:
    return (w.register_msgdef("visualization_msgs/msg/MarkerArray", msgdef("visualization_msgs/msg/MarkerArray")),
            w.register_msgdef("nav_msgs/msg/Path", msgdef("nav_msgs/msg/Path")))


def write_map_mcap(result: MapResult, classes: list[str], path: Path) -> None:
    """Objects and trajectory of a run: /objects at log time = iteration seconds, final /trajectory."""
    with open(path, "wb") as f:
        w = Writer(f)
        s_mk, s_path = _map_schemas(w)
        _map_messages(w, s_mk, s_path, result, classes)
        w.finish()


def write_report_mcap(results: dict[str, MapResult], log: MeasurementLog, path: Path) -> None:
    """Every method of a report in one recording: /<method>/objects (per iteration) and
    /<method>/trajectory, plus /ground_truth/path and /ground_truth/objects when the log has them."""
    classes = list(log.dataset["classes"])
    with open(path, "wb") as f:
        w = Writer(f)
        s_mk, s_path = _map_schemas(w)
        for name, result in results.items():
            _map_messages(w, s_mk, s_path, result, classes, f"/{name}")
        if log.gt_poses is not None:
            w.write_message("/ground_truth/path", s_path, _path(log.gt_poses, "map"), log_time=0, publish_time=0)
        if log.gt_objects is not None:
            w.write_message("/ground_truth/objects", s_mk, object_markers(log.gt_objects, classes, _stamp(0.0)),
                            log_time=0, publish_time=0)
        w.finish()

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
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.io import cdr
from npslam_cli.io.artifacts import MapResult, MeasurementLog
from npslam_cli.reporting.palette import class_color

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


class Writer:
    """An MCAP file of ROS 2 (CDR) messages: channels by topic, schemas by message name.

    `raw` takes a payload from `npslam_cli.io.cdr` (the bulk messages); `write` encodes a dict with
    mcap-ros2-support's encoder (the rare ones: images, clouds, image markers)."""

    def __init__(self, f: Any) -> None:
        self._w = McapWriter(f, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library="npslam")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}

    def _channel(self, topic: str, name: str) -> int:
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = self._w.register_schema(name, "ros2msg", msgdef(name).encode())
            self._channels[topic] = self._w.register_channel(topic, "cdr", self._schemas[name])
        return self._channels[topic]

    def raw(self, topic: str, name: str, data: bytes, t: int) -> None:
        self._w.add_message(self._channel(topic, name), log_time=t, data=data, publish_time=t)

    def write(self, topic: str, name: str, message: dict[str, Any], t: int) -> None:
        if name not in self._encoders:
            from mcap_ros2._dynamic import serialize_dynamic

            self._encoders[name] = serialize_dynamic(name, msgdef(name))[name]
        self.raw(topic, name, self._encoders[name](message), t)

    def finish(self) -> None:
        self._w.finish()


MARKERS, PATH = "visualization_msgs/msg/MarkerArray", "nav_msgs/msg/Path"


def _stamp(t: float) -> dict[str, int]:
    sec, nanosec = cdr.stamp(t)
    return {"sec": sec, "nanosec": nanosec}


SPHERE, TEXT, DELETEALL = 2, 9, 3
_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def object_markers(objects: pd.DataFrame, classes: list[str], t: float, frame_id: str = "map") -> bytes:
    """MarkerArray: a SPHERE and a TEXT_VIEW_FACING label per object (after a DELETEALL, so old ones vanish)."""
    sec, nsec = cdr.stamp(t)
    fid = frame_id.encode()
    xyz = objects[["x", "y", "z"]].to_numpy(dtype=float).tolist()
    ids = objects["object"].to_numpy(dtype=np.int64).tolist()
    labels = objects["label"].astype(str).tolist()
    colour = {c: class_color(classes, c) for c in set(labels)}
    c = cdr.marker_array(1 + 2 * len(ids))
    cdr.marker(c, fid, sec, nsec, b"objects", 0, SPHERE, DELETEALL, (0.0, 0.0, 0.0, *_IDENTITY), (0.1, 0.1, 0.1),
               (0.0, 0.0, 0.0, 0.9))
    for (x, y, z), k, lab in zip(xyz, ids, labels, strict=True):
        r, g, b = colour[lab]
        cdr.marker(c, fid, sec, nsec, b"objects", k, SPHERE, 0, (x, y, z, *_IDENTITY), (0.3, 0.3, 0.3), (r, g, b, 0.9))
        cdr.marker(c, fid, sec, nsec, b"labels", k, TEXT, 0, (x, y, z + 0.35, *_IDENTITY), (0.25, 0.25, 0.25),
                   (1.0, 1.0, 1.0, 0.9), f"{lab} #{k}".encode())
    return c.bytes()


def path_message(poses: pd.DataFrame, frame_id: str) -> bytes:
    """nav_msgs/Path of a pose table (stamp, x y z qx qy qz qw)."""
    return cdr.path(frame_id.encode(), poses["stamp"].to_numpy(dtype=float), poses[POSE_COLUMNS].to_numpy(dtype=float))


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


def write_measurement_mcap(log: MeasurementLog, path: Path, media: dict[int, FrameMedia] | None = None) -> None:
    """The measurement log as ROS 2 messages: /odom, /tf, /detections (markers in the sensor frame);
    with `media` (detect-ingest) also /camera/color/image/compressed, /camera/color/detections
    (ImageMarker boxes) and /detections/points (PointCloud2)."""
    sensor = str(log.dataset.get("frame_id", "base_link")).encode()
    classes = list(log.dataset["classes"])
    m = log.measurements
    order = np.argsort(m["frame"].to_numpy(), kind="stable")
    sorted_m = m.iloc[order]
    frames_of = sorted_m["frame"].to_numpy()
    with open(path, "wb") as f:
        w = Writer(f)
        odo = log.odometry
        for frame, stamp, pose in zip(odo["frame"].tolist(), odo["stamp"].to_numpy(dtype=float).tolist(),
                                      odo[POSE_COLUMNS].to_numpy(dtype=float).tolist(), strict=True):
            t = int(round(stamp * 1e9))
            sec, nsec = cdr.stamp(stamp)
            w.raw("/odom", "nav_msgs/msg/Odometry", cdr.odometry(sec, nsec, b"odom", sensor, tuple(pose)), t)
            w.raw("/tf", "tf2_msgs/msg/TFMessage", cdr.tf_message(sec, nsec, b"odom", sensor, tuple(pose)), t)
            lo, hi = np.searchsorted(frames_of, frame, "left"), np.searchsorted(frames_of, frame, "right")
            w.raw("/detections", MARKERS, _detection_markers(sorted_m.iloc[lo:hi] if hi > lo else None, sensor, sec, nsec,
                                                             classes), t)
            fm = media.get(int(frame)) if media is not None else None
            if fm is not None:
                st = {"sec": sec, "nanosec": nsec}
                fid = sensor.decode()
                if fm.jpeg is not None:
                    w.write("/camera/color/image/compressed", "sensor_msgs/msg/CompressedImage",
                            {"header": {"stamp": st, "frame_id": fid}, "format": "jpeg", "data": fm.jpeg}, t)
                for mk in _image_markers(fid, st, fm.boxes, classes):
                    w.write("/camera/color/detections", "visualization_msgs/msg/ImageMarker", mk, t)
                w.write("/detections/points", "sensor_msgs/msg/PointCloud2", _cloud(fid, st, fm.points, fm.point_ids), t)
        if log.gt_poses is not None:
            t_end = int(round(float(log.odometry["stamp"].iloc[-1]) * 1e9))
            w.raw("/ground_truth/path", PATH, path_message(log.gt_poses, "map"), t_end)
            if log.gt_objects is not None:
                w.raw("/ground_truth/objects", MARKERS, object_markers(log.gt_objects, classes, 0.0), t_end)
        w.finish()


def _map_messages(w: Writer, result: MapResult, classes: list[str], prefix: str = "") -> None:
    """`{prefix}/objects` once per iteration (log time = iteration seconds) and after the last,
    then `{prefix}/trajectory` (the final path) and `{prefix}/trajectory/pose` (one PoseStamped per
    pose at its recording time: the topic `evo_traj mcap` reads)."""
    its = result.iteration_objects
    last = 0
    if its is not None:
        for it, objs in its.groupby("iteration"):
            t = int(it) * 1_000_000_000
            w.raw(f"{prefix}/objects", MARKERS, object_markers(objs, classes, float(it)), t)
            last = t
    final = last + 1_000_000_000
    w.raw(f"{prefix}/objects", MARKERS, object_markers(result.objects, classes, final / 1e9), final)
    w.raw(f"{prefix}/trajectory", PATH, path_message(result.poses, "map"), final)
    stamps = result.poses["stamp"].to_numpy(dtype=float).tolist()
    for t, row in zip(stamps, result.poses[POSE_COLUMNS].to_numpy(dtype=float).tolist(), strict=True):
        sec, nsec = cdr.stamp(t)
        w.raw(f"{prefix}/trajectory/pose", "geometry_msgs/msg/PoseStamped", cdr.pose_stamped(b"map", sec, nsec, tuple(row)),
              int(round(t * 1e9)))


def write_map_mcap(result: MapResult, classes: list[str], path: Path) -> None:
    """Objects and trajectory of a run: /objects at log time = iteration seconds, final /trajectory."""
    with open(path, "wb") as f:
        w = Writer(f)
        _map_messages(w, result, classes)
        w.finish()


def write_report_mcap(results: dict[str, MapResult], log: MeasurementLog, path: Path) -> None:
    """Every method of a report in one recording: /<method>/objects (per iteration) and
    /<method>/trajectory, plus /ground_truth/path and /ground_truth/objects when the log has them."""
    classes = list(log.dataset["classes"])
    with open(path, "wb") as f:
        w = Writer(f)
        for name, result in results.items():
            _map_messages(w, result, classes, f"/{name}")
        if log.gt_poses is not None:
            w.raw("/ground_truth/path", PATH, path_message(log.gt_poses, "map"), 0)
        if log.gt_objects is not None:
            w.raw("/ground_truth/objects", MARKERS, object_markers(log.gt_objects, classes, 0.0), 0)
        w.finish()

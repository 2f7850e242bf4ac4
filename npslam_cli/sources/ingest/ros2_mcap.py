"""A ROS 2 MCAP recording (decoded with mcap-ros2-support from the schemas it embeds).

Topics are found by message type unless `ingest.topics` names them: colour
`sensor_msgs/Image` (rgb8/bgr8/mono8) or `sensor_msgs/CompressedImage`, depth
`sensor_msgs/Image` (16UC1 in depth_scale units, or 32FC1 meters), `sensor_msgs/CameraInfo`,
`vision_msgs/Detection2DArray`, and `nav_msgs/Odometry` (else `/tf` to the camera frame).
Every colour image is a frame; depth and detections are tied to it by header time within
`sync_tolerance`, odometry is interpolated at its time.
"""

from __future__ import annotations

import struct
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.errors import InputError
from npslam_cli.sources.ingest import DETECTION_COLUMNS, Frame, Intrinsics, Recording, constant, interpolate_poses, nearest
from npslam_cli.sources.ingest.detections import NO_FRAME, UNKNOWN_CLASS, class_names

COLOR_ENCODINGS = {"rgb8", "bgr8", "mono8", "rgba8", "bgra8"}
DEPTH_ENCODINGS = {"16UC1", "mono16", "32FC1"}


def _t(stamp: Any) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def decode_image(msg: Any, schema: str, depth_scale: float, where: str) -> np.ndarray:
    """A colour image as RGB uint8, or a depth image as float32 meters."""
    if schema == "sensor_msgs/msg/CompressedImage":
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(Path(where), f"a CompressedImage ({msg.format}) that does not decode")
        if img.dtype == np.uint16:
            return img.astype(np.float32) / depth_scale
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    enc, h, w = msg.encoding, int(msg.height), int(msg.width)
    raw = bytes(msg.data)
    dtype = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}.get(enc, np.uint8)
    chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(enc, 1)
    if enc not in COLOR_ENCODINGS | DEPTH_ENCODINGS:
        raise InputError(Path(where), f"image encoding {enc!r} is not supported")
    itemsize = np.dtype(dtype).itemsize
    arr = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<"))
    row = int(msg.step) // itemsize
    arr = arr.reshape(h, row)[:, : w * chans].reshape(h, w, chans) if chans > 1 else arr.reshape(h, row)[:, :w]
    if enc in ("16UC1", "mono16"):
        return arr.astype(np.float32) / depth_scale
    if enc == "32FC1":
        return np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if enc == "mono8":
        return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_GRAY2RGB)
    rgb = arr[..., :3]
    return np.ascontiguousarray(rgb[..., ::-1] if enc.startswith("bgr") else rgb)


class Ros2Mcap:
    """Reader of ROS 2 MCAP recordings."""

    name = "ros2-mcap"

    def detect(self, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() == ".mcap"

    def read(self, path: Path, cfg: IngestConfig, intrinsics: Intrinsics | None, detections: Path | None) -> Recording:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        msgs: dict[str, list[tuple[str, Any]]] = defaultdict(list)
        try:
            with open(path, "rb") as stream:
                reader = make_reader(stream, decoder_factories=[DecoderFactory()])
                for sch, channel, _, ros_msg in reader.iter_decoded_messages():
                    msgs[channel.topic].append((sch.name if sch else "", ros_msg))
        except (McapError, ValueError, KeyError, OSError, EOFError, struct.error) as exc:
            raise InputError(path, f"not a readable ROS 2 MCAP ({exc or type(exc).__name__})") from exc
        if not msgs:
            raise InputError(path, "the recording holds no messages")
        by_type: dict[str, list[str]] = defaultdict(list)
        for topic, lst in msgs.items():
            by_type[lst[0][0]].append(topic)
        topics = dict(cfg.topics)

        def pick(role: str, schema: str, want: set[str] | None = None) -> str | None:
            if role in topics:
                if topics[role] not in msgs:
                    raise InputError(path, f"topic {topics[role]} ({role}) is not in the recording")
                return topics[role]
            for t in sorted(by_type.get(schema, [])):
                if want is None or msgs[t][0][1].encoding in want:
                    return t
            return None

        color = pick("color", "sensor_msgs/msg/Image", COLOR_ENCODINGS) or pick("color", "sensor_msgs/msg/CompressedImage")
        depth = pick("depth", "sensor_msgs/msg/Image", DEPTH_ENCODINGS)
        if color is None or depth is None:
            raise InputError(path, "needs a colour image topic and a depth image topic (sensor_msgs/Image)")
        where = str(path)
        frames: list[Frame] = []
        frame_ids: list[str] = []
        for n, (schema, msg) in enumerate(msgs[color]):
            img = decode_image(msg, schema, cfg.depth_scale, where)
            frames.append(Frame(n, _t(msg.header.stamp), constant(img), constant(None), f"{color}#{n}"))
            frame_ids.append(msg.header.frame_id)
        frames.sort(key=lambda f: f.stamp)
        for n, f in enumerate(frames):
            f.index = n
        fstamps = np.array([f.stamp for f in frames])
        depth_msgs = msgs[depth]
        dstamps = np.array([_t(m.header.stamp) for _, m in depth_msgs])
        order = np.argsort(dstamps, kind="stable")
        if len(dstamps):
            di, ddt = nearest(dstamps[order], fstamps)
            for f, i, dt in zip(frames, di, ddt, strict=True):
                if dt <= cfg.sync_tolerance:
                    schema, m = depth_msgs[int(order[i])]
                    f.load_depth = constant(decode_image(m, schema, cfg.depth_scale, where))
        info = pick("camera_info", "sensor_msgs/msg/CameraInfo")
        intr = intrinsics
        if intr is None:
            if info is None:
                raise InputError(path, "no sensor_msgs/CameraInfo topic: pass --intrinsics fx,fy,cx,cy")
            k = msgs[info][0][1].k
            ci = msgs[info][0][1]
            intr = Intrinsics(float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(ci.width), int(ci.height))
        table, dropped, n_read = self._detections(path, msgs, pick("detections", "vision_msgs/msg/Detection2DArray"),
                                                  frames, cfg)
        odom = self._odometry(msgs, pick("odometry", "nav_msgs/msg/Odometry"), frames, frame_ids, cfg, path)
        return Recording(frames, intr, table, odom, str(path), dropped, n_read, True)

    def _detections(self, path: Path, msgs: dict[str, list[tuple[str, Any]]], topic: str | None, frames: list[Frame],
                    cfg: IngestConfig) -> tuple[pd.DataFrame, Counter[str], int]:
        if topic is None:
            raise InputError(path, "no vision_msgs/Detection2DArray topic in the recording")
        names = class_names(cfg.classes, "yolo-txt")
        fstamps = np.array([f.stamp for f in frames])
        rows, dropped, n_read = [], Counter[str](), 0
        for _, arr in msgs[topic]:
            i, dt = nearest(fstamps, np.array([_t(arr.header.stamp)]))
            for d in arr.detections:
                n_read += 1
                if dt[0] > cfg.sync_tolerance:
                    dropped[NO_FRAME] += 1
                    continue
                hyp = max(d.results, key=lambda r: r.hypothesis.score) if d.results else None
                cid = hyp.hypothesis.class_id if hyp is not None else cfg.label
                label = names.get(int(cid)) if str(cid).isdigit() else str(cid)
                if label is None:
                    dropped[UNKNOWN_CLASS] += 1
                    continue
                cx, cy, w, h = d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y
                rows.append({"frame": int(i[0]), "label": label, "score": float(hyp.hypothesis.score) if hyp else 1.0,
                             "x1": cx - w / 2, "y1": cy - h / 2, "x2": cx + w / 2, "y2": cy + h / 2})
        df = pd.DataFrame(rows, columns=DETECTION_COLUMNS).astype({"frame": "int64"})
        return df.sort_values(["frame", "x1", "y1"], kind="stable").reset_index(drop=True), dropped, n_read

    def _odometry(self, msgs: dict[str, list[tuple[str, Any]]], topic: str | None, frames: list[Frame],
                  frame_ids: list[str], cfg: IngestConfig, path: Path) -> pd.DataFrame | None:
        rows = []
        if topic is not None:
            for _, m in msgs[topic]:
                p, q = m.pose.pose.position, m.pose.pose.orientation
                rows.append((_t(m.header.stamp), p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        elif "/tf" in msgs:
            child = frame_ids[0] if frame_ids and frame_ids[0] else None
            for _, m in msgs["/tf"]:
                for tr in m.transforms:
                    if child is None or tr.child_frame_id == child:
                        p, q = tr.transform.translation, tr.transform.rotation
                        rows.append((_t(tr.header.stamp), p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        if not rows:
            return None
        src = pd.DataFrame(rows, columns=["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"])
        t = np.array([f.stamp for f in frames])
        poses, ok = interpolate_poses(src, t, cfg.sync_tolerance)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            raise InputError(path, f"odometry ({topic or '/tf'}) does not cover frame {k} at t={t[k]:.3f}")
        df = pd.DataFrame(poses, columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
        df.insert(0, "stamp", t)
        df.insert(0, "frame", np.arange(len(t), dtype=np.int64))
        return df

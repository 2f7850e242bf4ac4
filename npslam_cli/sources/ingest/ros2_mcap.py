"""A ROS 2 MCAP recording (decoded with mcap-ros2-support from the schemas it embeds).

Topics are found by message type unless `ingest.topics` names them: colour
`sensor_msgs/Image` (rgb8/bgr8/mono8) or `sensor_msgs/CompressedImage`, depth
`sensor_msgs/Image` (16UC1 in depth_scale units, or 32FC1 meters), `sensor_msgs/CameraInfo`,
`vision_msgs/Detection2DArray`, and `nav_msgs/Odometry` (else `/tf` to the camera frame).
Every colour image is a frame; depth and detections are tied to it by header time within
`sync_tolerance`, odometry is interpolated at its time.

The recording is read as a stream, one chunk at a time: the small messages that are needed
(camera info, detections, odometry, /tf) are decoded and kept, the images are not kept at all,
only their header and where they are in the file. A frame's colour or depth image is read
(its chunk alone), decoded and converted when it is asked for, so memory does not grow with
the length of the recording and the image decoding runs on whichever worker processes that
frame. Messages keep the order the `mcap` reader gives (log time, then position in the file).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import IngestConfig
from npslam_cli.errors import InputError
from npslam_cli.sources.ingest import DETECTION_COLUMNS, Frame, Intrinsics, Recording, constant, interpolate_poses, nearest
from npslam_cli.sources.ingest.detections import NO_FRAME, UNKNOWN_CLASS, class_names
from npslam_cli.sources.ingest.mcap_stream import (  # noqa: F401 (decode_image: for the tests and benchmarks)
    COLOR_ENCODINGS,
    COMPRESSED,
    DEPTH_ENCODINGS,
    IMAGE,
    KEPT_SCHEMAS,
    ImageRef,
    McapScan,
    McapSource,
    _read_errors,
    _t,
    decode_image,
    scan_mcap,
)


class Ros2Mcap:
    """Reader of ROS 2 MCAP recordings."""

    name = "ros2-mcap"

    def detect(self, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() == ".mcap"

    def read(self, path: Path, cfg: IngestConfig, intrinsics: Intrinsics | None, detections: Path | None) -> Recording:
        topics = dict(cfg.topics)
        scan = self.scan(path, set(topics.values()) | {"/tf"})
        if not scan.schemas:
            raise InputError(path, "the recording holds no messages")
        msgs, images = scan.msgs, scan.images
        by_type: dict[str, list[str]] = defaultdict(list)
        for topic, schema_name in scan.schemas.items():
            by_type[schema_name].append(topic)

        def pick(role: str, schema: str, want: set[str] | None = None) -> str | None:
            if role in topics:
                if topics[role] not in scan.schemas:
                    raise InputError(path, f"topic {topics[role]} ({role}) is not in the recording")
                return topics[role]
            for t in sorted(by_type.get(schema, [])):
                if want is None or images[t][0].encoding in want:
                    return t
            return None

        color = pick("color", IMAGE, COLOR_ENCODINGS) or pick("color", COMPRESSED)
        depth = pick("depth", IMAGE, DEPTH_ENCODINGS)
        if color is None or depth is None:
            raise InputError(path, "needs a colour image topic and a depth image topic (sensor_msgs/Image)")
        for role, topic in (("color", color), ("depth", depth)):
            if topic not in images:
                raise InputError(path, f"topic {topic} ({role}) holds no sensor_msgs/Image or CompressedImage")
        src = self.source(path, scan)
        frames: list[Frame] = []
        frame_ids: list[str] = []
        for n, ref in enumerate(images[color]):
            if ref.schema == IMAGE and ref.encoding not in COLOR_ENCODINGS | DEPTH_ENCODINGS:
                raise InputError(path, f"image encoding {ref.encoding!r} is not supported")
            frames.append(Frame(n, ref.stamp, src.loader(ref, cfg.depth_scale), constant(None), f"{color}#{n}"))
            frame_ids.append(ref.frame_id)
        frames.sort(key=lambda f: f.stamp)
        for n, f in enumerate(frames):
            f.index = n
        fstamps = np.array([f.stamp for f in frames])
        depth_refs = images[depth]
        dstamps = np.array([r.stamp for r in depth_refs])
        order = np.argsort(dstamps, kind="stable")
        if len(dstamps):
            di, ddt = nearest(dstamps[order], fstamps)
            for f, i, dt in zip(frames, di, ddt, strict=True):
                if dt <= cfg.sync_tolerance:
                    ref = depth_refs[int(order[i])]
                    if ref.schema == IMAGE and ref.encoding not in COLOR_ENCODINGS | DEPTH_ENCODINGS:
                        raise InputError(path, f"image encoding {ref.encoding!r} is not supported")
                    f.load_depth = src.loader(ref, cfg.depth_scale)
        info = pick("camera_info", "sensor_msgs/msg/CameraInfo")
        intr = intrinsics
        if intr is None:
            if info is None or not msgs.get(info):
                raise InputError(path, "no sensor_msgs/CameraInfo topic: pass --intrinsics fx,fy,cx,cy")
            k = msgs[info][0][1].k
            ci = msgs[info][0][1]
            intr = Intrinsics(float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(ci.width), int(ci.height))
        table, dropped, n_read = self._detections(path, msgs, pick("detections", "vision_msgs/msg/Detection2DArray"),
                                                  frames, cfg)
        odom = self._odometry(msgs, pick("odometry", "nav_msgs/msg/Odometry"), frames, frame_ids, cfg, path)
        return Recording(frames, intr, table, odom, str(path), dropped, n_read, True)

    def scan(self, path: Path, wanted: set[str]) -> McapScan:
        """One pass over the recording (`scan_mcap`); the ROS bag reader replaces it."""
        try:
            return scan_mcap(path, wanted)
        except _read_errors() as exc:
            raise InputError(path, f"not a readable ROS 2 MCAP ({exc or type(exc).__name__})") from exc

    def source(self, path: Path, scan: McapScan) -> Any:
        """What reads a frame's image when it is asked for (`McapSource.loader`)."""
        return McapSource(path, scan.decoders)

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
                # ROS 1 vision_msgs (noetic) has id and score on the hypothesis itself, and a Pose2D centre
                results = [getattr(r, "hypothesis", r) for r in d.results]
                hyp = max(results, key=lambda r: r.score) if results else None
                cid = (hyp.class_id if hasattr(hyp, "class_id") else hyp.id) if hyp is not None else cfg.label
                label = names.get(int(cid)) if str(cid).isdigit() else str(cid)
                if label is None:
                    dropped[UNKNOWN_CLASS] += 1
                    continue
                c = getattr(d.bbox.center, "position", d.bbox.center)
                cx, cy, w, h = c.x, c.y, d.bbox.size_x, d.bbox.size_y
                rows.append({"frame": int(i[0]), "label": label, "score": float(hyp.score) if hyp else 1.0,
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

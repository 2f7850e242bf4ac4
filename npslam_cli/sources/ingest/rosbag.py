"""A ROS 1 `.bag` or a rosbag2 folder (sqlite3 `.db3` or MCAP, with `metadata.yaml`) recording, read with rosbags'
AnyReader: the same topics, roles and checks as a ROS 2 MCAP (`ros2_mcap`), from the bag's own message definitions
(ROS 1 bags carry them; a rosbag2 folder of sqlite3 gets ROS 2 Humble's with vision_msgs registered).

One pass keeps the small messages decoded and each image's header and place (its connection and log time); a
frame's image is read again, alone, when it is asked for, so memory does not grow with the recording.
"""

from __future__ import annotations

import os
import threading
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from npslam_cli.errors import InputError
from npslam_cli.sources.ingest.mcap_stream import COMPRESSED, IMAGE, KEPT_SCHEMAS, ImageRef, McapScan, _t, decode_image
from npslam_cli.sources.ingest.ros2_mcap import Ros2Mcap


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    from npslam_cli.io.mcap import typestore

    return AnyReader([Path(path)], default_typestore=typestore())


def _bag_errors() -> tuple[type[Exception], ...]:
    from rosbags.highlevel import AnyReaderError

    return (AnyReaderError, OSError, ValueError, KeyError, IndexError, EOFError)


class BagSource:
    """Reads one image message again by its connection and log time (one open reader per thread)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._local = threading.local()

    def message(self, ref: ImageRef) -> Any:
        try:
            # one reader per thread and process: a forked worker must not share its parent's file offset
            reader = getattr(self._local, "reader", None)
            if reader is None or self._local.pid != os.getpid():
                reader = self._local.reader = _reader(self.path).__enter__()
                self._local.pid = os.getpid()
            conns = [c for c in reader.connections if c.id == ref.channel]
            for k, (conn, _, raw) in enumerate(reader.messages(connections=conns, start=ref.log_time, stop=ref.log_time + 1)):
                if k == ref.index:
                    return reader.deserialize(raw, conn.msgtype)
        except _bag_errors() as exc:
            raise InputError(self.path, f"not a readable ROS bag ({type(exc).__name__}: {exc})") from exc
        raise InputError(self.path, f"the image at log time {ref.log_time} is not there any more: the bag changed")

    def loader(self, ref: ImageRef, depth_scale: float) -> Callable[[], np.ndarray | None]:
        return lambda: decode_image(self.message(ref), ref.schema, depth_scale, str(self.path))


class RosBag(Ros2Mcap):
    """Reader of ROS 1 bags and rosbag2 folders (the ROS 2 MCAP reader's roles over rosbags' AnyReader)."""

    name = "rosbag"

    def detect(self, path: Path) -> bool:
        return (path.is_file() and path.suffix.lower() == ".bag") or (path.is_dir() and (path / "metadata.yaml").is_file())

    def scan(self, path: Path, wanted: set[str]) -> McapScan:
        msgs: dict[str, list[tuple[str, Any]]] = defaultdict(list)
        images: dict[str, list[ImageRef]] = defaultdict(list)
        schemas: dict[str, str] = {}
        seen: dict[tuple[int, int], int] = defaultdict(int)  # messages of a connection at one log time so far
        try:
            with _reader(path) as reader:
                for conn, t, raw in reader.messages():
                    schemas.setdefault(conn.topic, conn.msgtype)
                    index = seen[(conn.id, t)]
                    seen[(conn.id, t)] += 1
                    if conn.msgtype in (IMAGE, COMPRESSED):
                        m = reader.deserialize(raw, conn.msgtype)
                        enc = str(m.encoding) if conn.msgtype == IMAGE else str(m.format)
                        images[conn.topic].append(ImageRef(conn.msgtype, _t(m.header.stamp), str(m.header.frame_id), enc,
                                                           conn.id, index, conn.id, t))
                    elif conn.msgtype in KEPT_SCHEMAS or conn.topic in wanted:
                        msgs[conn.topic].append((conn.msgtype, reader.deserialize(raw, conn.msgtype)))
        except _bag_errors() as exc:
            raise InputError(path, f"not a readable ROS bag ({type(exc).__name__}: {' '.join(str(exc).split())})") from exc
        return McapScan(dict(msgs), dict(images), schemas, {})

    def source(self, path: Path, scan: McapScan) -> Any:
        return BagSource(path)

"""An MCAP file of ROS 2 (CDR) messages (`Writer`), and the stamps its messages carry."""

from __future__ import annotations

from typing import Any

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from npslam_cli.io import cdr
from npslam_cli.io.mcap.messages import msgdef


class Writer:
    """An MCAP file of ROS 2 (CDR) messages: channels by topic, schemas by message name.

    `raw` takes a payload from `npslam_cli.io.cdr` (the bulk messages); `write` encodes a dict with
    mcap-ros2-support's encoder (the rare ones: images, clouds, image markers and annotations)."""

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
        self.raw(topic, name, self.encode(name, message), t)

    def encode(self, name: str, message: dict[str, Any]) -> bytes:
        if name not in self._encoders:
            from mcap_ros2._dynamic import serialize_dynamic

            self._encoders[name] = serialize_dynamic(name, msgdef(name))[name]
        data: bytes = self._encoders[name](message)
        return data

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (Foxglove lists them; ROS tools skip them)."""
        self._w.add_metadata(name, data)

    def finish(self) -> None:
        self._w.finish()


Msg = tuple[int, str, str, bytes]  # log time (ns), topic, message name, CDR payload


def _stamp(t: float) -> dict[str, int]:
    sec, nanosec = cdr.stamp(t)
    return {"sec": sec, "nanosec": nanosec}


def _ns(t: float) -> int:
    return int(round(t * 1e9))

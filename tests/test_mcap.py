"""MCAP recordings read back by an independent reader (rosbags)."""

from __future__ import annotations

from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from npslam_cli.config import OptimizeConfig
from npslam_cli.mcap_io import write_map_mcap, write_measurement_mcap
from npslam_cli.optimize import optimize


def _messages(path: Path):
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        for c, t, raw in r.messages():
            yield c.topic, t, r.deserialize(raw, c.msgtype)


def test_measurement_mcap(small_log, tmp_path):
    """One odometry and /tf message per frame, one sphere per detection, labels as text."""
    path = tmp_path / "m.mcap"
    write_measurement_mcap(small_log, path)
    msgs = list(_messages(path))
    odom = [m for topic, _, m in msgs if topic == "/odom"]
    assert len(odom) == len(small_log.odometry)
    assert abs(odom[5].pose.pose.position.x - small_log.odometry["x"].iloc[5]) < 1e-9
    spheres = [mk for topic, _, m in msgs if topic == "/detections" for mk in m.markers if mk.type == 2]
    assert len(spheres) == len(small_log.measurements)
    texts = {mk.text.split()[0] for topic, _, m in msgs if topic == "/detections" for mk in m.markers if mk.type == 9}
    assert texts <= set(small_log.dataset["classes"])


def test_map_mcap_marker_count(paper_log, tmp_path):
    """The last /objects message has one sphere per object; one message per iteration before it."""
    res = optimize(paper_log, paper_log.odometry, OptimizeConfig(method="oracle"))
    path = tmp_path / "map.mcap"
    write_map_mcap(res, paper_log.dataset["classes"], path)
    objs = [m for topic, _, m in _messages(path) if topic == "/objects"]
    final = [mk for mk in objs[-1].markers if mk.type == 2 and mk.action == 0]
    assert len(final) == len(res.objects) == 15
    assert len(objs) == res.iteration_objects["iteration"].nunique() + 1
    paths = [m for topic, _, m in _messages(path) if topic == "/trajectory"]
    assert len(paths[0].poses) == len(res.poses)

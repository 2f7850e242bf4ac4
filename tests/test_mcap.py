"""MCAP recordings read back by an independent reader (rosbags)."""

from __future__ import annotations

from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.optimize import optimize
from npslam_cli.io.mcap import write_map_mcap, write_measurement_mcap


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
    """The final /objects has one ellipsoid per object; each iteration's map is a topic of its own."""
    res = optimize(paper_log, paper_log.odometry, OptimizeConfig(method="oracle"))
    path = tmp_path / "map.mcap"
    write_map_mcap(res, paper_log, path)
    msgs = list(_messages(path))
    objs = [m for topic, _, m in msgs if topic == "/objects"]
    final = [mk for mk in objs[-1].markers if mk.type == 2 and mk.action == 0]
    assert len(objs) == 1 and len(final) == len(res.objects) == 15
    its = {topic for topic, _, _ in msgs if topic.startswith("/iterations/")}
    assert its == {f"/iterations/{k}/objects" for k in res.iteration_objects["iteration"].unique()}
    paths = [m for topic, _, m in msgs if topic == "/trajectory"]
    assert len(paths[0].poses) == len(res.poses)


def test_fast_cdr_equals_mcap_ros2():
    """npslam_cli.io.cdr's bulk encoders give the bytes mcap-ros2-support's dynamic encoder gives."""
    import numpy as np
    import pandas as pd
    from mcap_ros2._dynamic import serialize_dynamic

    from npslam_cli.io import cdr
    from npslam_cli.io.mcap import msgdef

    def enc(name):
        return serialize_dynamic(name, msgdef(name))[name]

    rng = np.random.default_rng(0)
    dicts, c = [], cdr.marker_array(3)
    for i, (text, pts) in enumerate([("", None), ("chair #12", None), ("ab", rng.random((3, 3)))]):
        xyz = rng.random(3)
        d = {"header": {"stamp": {"sec": 5, "nanosec": 7}, "frame_id": "map"}, "ns": "objects", "id": i, "type": 2,
             "action": 0, "pose": {"position": dict(zip("xyz", xyz, strict=True)),
                                   "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
             "scale": {"x": 0.3, "y": 0.3, "z": 0.3}, "color": {"r": 0.1, "g": 0.2, "b": 0.3, "a": 0.9},
             "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "text": text}
        colors = None
        if pts is not None:
            d["points"] = [dict(zip("xyz", p, strict=True)) for p in pts]
            d["colors"] = [{"r": 0.5, "g": 0.25, "b": 0.125, "a": 1.0}] * 3
            colors = np.tile([0.5, 0.25, 0.125, 1.0], (3, 1))
        dicts.append(d)
        cdr.marker(c, b"map", 5, 7, b"objects", i, 2, 0, (*xyz, 0.0, 0.0, 0.0, 1.0), (0.3, 0.3, 0.3), (0.1, 0.2, 0.3, 0.9),
                   text.encode(), pts, colors)
    assert c.bytes() == enc("visualization_msgs/msg/MarkerArray")({"markers": dicts})

    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    poses = pd.DataFrame(rng.random((5, 7)), columns=cols)
    stamps = np.arange(5) * 0.1 + 3.0
    msg = {"header": {"stamp": {"sec": 3, "nanosec": 400_000_000}, "frame_id": "map"},
           "poses": [{"header": {"stamp": dict(zip(("sec", "nanosec"), cdr.stamp(t), strict=True)), "frame_id": "map"},
                      "pose": {"position": dict(zip("xyz", r[:3], strict=True)),
                               "orientation": dict(zip("xyzw", r[3:], strict=True))}}
                     for t, r in zip(stamps, poses.to_numpy(), strict=True)]}
    assert cdr.path(b"map", stamps, poses.to_numpy()) == enc("nav_msgs/msg/Path")(msg)

    p = tuple(rng.random(7))
    pose = {"position": dict(zip("xyz", p[:3], strict=True)), "orientation": dict(zip("xyzw", p[3:], strict=True))}
    zero = [0.0] * 36
    odom = {"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "odom"}, "child_frame_id": "base_link",
            "pose": {"pose": pose, "covariance": zero},
            "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                      "covariance": zero}}
    assert cdr.odometry(1, 2, b"odom", b"base_link", p) == enc("nav_msgs/msg/Odometry")(odom)
    tf = {"transforms": [{"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "odom"}, "child_frame_id": "cam",
                          "transform": {"translation": pose["position"], "rotation": pose["orientation"]}}]}
    assert cdr.tf_message(1, 2, b"odom", b"cam", p) == enc("tf2_msgs/msg/TFMessage")(tf)
    ps = {"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "map"}, "pose": pose}
    assert cdr.pose_stamped(b"map", 1, 2, p) == enc("geometry_msgs/msg/PoseStamped")(ps)
    q = tuple(rng.random(7))
    tf2 = {"transforms": [tf["transforms"][0], {"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "map"},
                                                "child_frame_id": "odom",
                                                "transform": {"translation": dict(zip("xyz", q[:3], strict=True)),
                                                              "rotation": dict(zip("xyzw", q[3:], strict=True))}}]}
    assert cdr.transforms(1, 2, [(b"odom", b"cam", p), (b"map", b"odom", q)]) == enc("tf2_msgs/msg/TFMessage")(tf2)


def test_fast_scene_update_equals_mcap_ros2():
    """cdr.scene_update / scene_entity give the bytes of mcap-ros2-support's encoder for foxglove_msgs/SceneUpdate
    (with and without the delete-all, strings of every length phase, entities with no or several primitives)."""
    import numpy as np
    from mcap_ros2._dynamic import serialize_dynamic

    from npslam_cli.io import cdr
    from npslam_cli.io.mcap import msgdef

    name = "foxglove_msgs/msg/SceneUpdate"
    enc = serialize_dynamic(name, msgdef(name))[name]
    rng = np.random.default_rng(1)

    def pose(v):
        return {"position": dict(zip("xyz", v[:3], strict=True)), "orientation": dict(zip("xyzw", v[3:], strict=True))}

    def rgba(v):
        return dict(zip("rgba", v, strict=True))

    for delete in (None, (3, 4)):
        dicts, c = [], cdr.scene_update(4, delete)
        for k in range(4):
            meta = [(b"class" * k, b"x" * (k + 1)), (b"n", str(k).encode())][: k % 3]
            spheres = [(tuple(rng.random(7)), tuple(rng.random(3)), tuple(rng.random(4))) for _ in range(k % 2 + (k == 3))]
            texts = [(tuple(rng.random(7)), 0.15, tuple(rng.random(4)), f"chair #{k}\np".encode()[: 3 + k])
                     for _ in range((k + 1) % 3)]
            fid, eid = b"map"[: k + 1] or b"m", str(10 ** k).encode()
            cdr.scene_entity(c, 5, 7, fid, eid, meta, spheres, texts)
            dicts.append({"timestamp": {"sec": 5, "nanosec": 7}, "frame_id": fid.decode(), "id": eid.decode(),
                          "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
                          "metadata": [{"key": a.decode(), "value": b.decode()} for a, b in meta],
                          "arrows": [], "cubes": [], "cylinders": [], "lines": [], "triangles": [], "models": [],
                          "spheres": [{"pose": pose(p), "size": dict(zip("xyz", s, strict=True)), "color": rgba(col)}
                                      for p, s, col in spheres],
                          "texts": [{"pose": pose(p), "billboard": True, "font_size": f, "scale_invariant": False,
                                     "color": rgba(col), "text": t.decode()} for p, f, col, t in texts]})
        deletions = [] if delete is None else [{"timestamp": {"sec": 3, "nanosec": 4}, "type": 1, "id": ""}]
        assert c.bytes() == enc({"deletions": deletions, "entities": dicts})


def test_trajectory_topic_evo_reads(paper_log, tmp_path):
    """map.mcap's /trajectory/pose (PoseStamped at recording time) is what `evo_traj mcap` reads; it equals poses.parquet."""
    import os
    import shutil
    import subprocess
    import sys

    import numpy as np

    res = optimize(paper_log, paper_log.odometry, OptimizeConfig(method="oracle"))
    path = tmp_path / "map.mcap"
    write_map_mcap(res, paper_log, path)
    poses = [(t, m) for topic, t, m in _messages(path) if topic == "/trajectory/pose"]
    assert len(poses) == len(res.poses)
    assert [t for t, _ in poses] == sorted(t for t, _ in poses)
    xyz = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in poses])
    np.testing.assert_allclose(xyz, res.poses[["x", "y", "z"]].to_numpy(), atol=1e-12)
    evo = Path(sys.executable).with_name("evo_traj")
    evo_cmd = [str(evo)] if evo.exists() else ([shutil.which("evo_traj")] if shutil.which("evo_traj") else None)
    if evo_cmd is None:
        return
    (tmp_path / "home").mkdir()
    out = subprocess.run([*evo_cmd, "mcap", str(path), "/trajectory/pose", "--save_as_tum"], cwd=tmp_path, capture_output=True,
                         text=True, env={**os.environ, "HOME": str(tmp_path / "home")}, timeout=120)
    assert out.returncode == 0, out.stderr[-1000:]
    tum = np.loadtxt(next(tmp_path.glob("*.tum")))
    assert len(tum) == len(res.poses)
    np.testing.assert_allclose(tum[:, 1:4], res.poses[["x", "y", "z"]].to_numpy(), atol=1e-6)


def test_shipped_message_definitions_are_rosbags_own():
    """msgdefs.json (what the writers register, so that a process never builds rosbags' typestore to write a map)
    holds exactly what rosbags generates for each message, and every message the map and log writers use."""
    import json

    from npslam_cli.io import mcap as m

    shipped = json.loads(m.MSGDEFS_FILE.read_text())
    assert {m.MARKERS, m.PATH, m.TF, m.POSE_STAMPED, m.SCENE, m.ANNOTATIONS} <= set(shipped)
    for name, text in shipped.items():
        assert text == m.generated_msgdef(name), name

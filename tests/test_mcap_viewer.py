"""MCAPs a viewer shows right, read back with rosbags (and mcap-ros2-support's decoder): every frame in the /tf
tree, every time on the recording's clock, the ground truth tied to map by the report's alignment, objects as
covariance ellipsoids, Foxglove's channels, and CameraInfo + depth for detect-ingest."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from npslam_cli import pipeline
from npslam_cli.config import NpslamConfig
from npslam_cli.core.geometry import POSE_COLUMNS, to_matrices
from npslam_cli.io.artifacts import MapResult, read_log, read_map
from npslam_cli.io.mcap import SIGMA, typestore, write_map_mcap
from npslam_cli.reporting.metrics import alignment


def _read(path: Path) -> list[tuple[str, str, int, object]]:
    """(topic, message type, log time ns, message) of every message, in log-time order."""
    with AnyReader([path], default_typestore=typestore()) as r:
        return [(c.topic, c.msgtype, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]


def _frame_ids(msg: object) -> set[str]:
    """Every frame_id / child_frame_id anywhere in a message (headers, markers, path poses, scene entities), but empty ones."""
    out: set[str] = set()

    def walk(o: object) -> None:
        fields = getattr(o, "__dataclass_fields__", None)
        if fields is not None:
            for name in fields:
                v = getattr(o, name)
                if name in ("frame_id", "child_frame_id") and isinstance(v, str):
                    if v:  # a Marker's unused texture image has an empty header
                        out.add(v)
                else:
                    walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)

    walk(msg)
    return out


def _matrix(tf: object) -> np.ndarray:
    t, q = tf.transform.translation, tf.transform.rotation
    return to_matrices(np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w]))[0]


def _tree(msgs) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """child -> parent over /tf and /tf_static, and the static transforms by child."""
    parent: dict[str, str] = {}
    static: dict[str, np.ndarray] = {}
    for topic, _, _, m in msgs:
        if topic in ("/tf", "/tf_static"):
            for tf in m.transforms:
                assert parent.setdefault(tf.child_frame_id, tf.header.frame_id) == tf.header.frame_id  # one parent
                if topic == "/tf_static":
                    static[tf.child_frame_id] = _matrix(tf)
    return parent, static


def _root(frame: str, parent: dict[str, str]) -> str:
    seen = []
    while frame in parent:
        seen.append(frame)
        frame = parent[frame]
        assert frame not in seen, "a cycle in /tf"
    return frame


def _check_frames_and_clock(path: Path, stamps: np.ndarray, root: str = "map") -> list:
    """Every frame id of every message hangs under `root` in the /tf tree; every log time lies on the recording's
    clock (first to last odometry stamp)."""
    msgs = _read(path)
    parent, _ = _tree(msgs)
    used = set().union(*(_frame_ids(m) for _, _, _, m in msgs))
    assert root in used
    for f in used:
        assert f == root or f in parent, f"{path.name}: frame {f!r} is not in the /tf tree"
        assert _root(f, parent) == root, f
    lo, hi = int(round(stamps.min() * 1e9)), int(round(stamps.max() * 1e9))
    outside = [(topic, t) for topic, _, t, _ in msgs if not lo <= t <= hi]
    assert not outside, outside[:3]
    return msgs


@pytest.fixture(scope="module")
def runs(stage_dirs, tmp_path_factory) -> Path:
    """np-graph from the shared fbf-init, and a report of both (stage functions, as the CLI runs them)."""
    root = tmp_path_factory.mktemp("viewer")
    cfg = NpslamConfig.model_validate({"optimize": {"method": "np-graph"}})
    pipeline.optimize_run(cfg, stage_dirs / "fbf", root / "np")
    pipeline.report(NpslamConfig(), [root / "np", stage_dirs / "fbf"], root / "report")
    return root


def test_frames_and_clock(stage_dirs, runs):
    """measurements.mcap, both map.mcap and the report's: all frames in the /tf tree under map, all log times within
    the recording, the final map (and each iteration's) at the last stamp, in its header too."""
    log = read_log(stage_dirs / "sim")
    stamps = log.odometry["stamp"].to_numpy()
    t_end = int(round(stamps.max() * 1e9))
    measured = _check_frames_and_clock(stage_dirs / "sim" / "measurements.mcap", stamps, root="odom")
    for path, prefix in ((stage_dirs / "fbf" / "map.mcap", ""), (runs / "np" / "map.mcap", ""),
                         (runs / "report" / "map.mcap", "/np-graph")):
        msgs = _check_frames_and_clock(path, stamps)
        topics = {topic for topic, *_ in msgs}
        assert {"/tf", f"{prefix}/objects", f"{prefix}/objects/scene", f"{prefix}/trajectory/pose"} <= topics
        final = [(t, m) for topic, _, t, m in msgs if topic == f"{prefix}/objects" or topic.startswith(f"{prefix}/iterations/")]
        assert len(final) >= 2 and {t for t, _ in final} == {t_end}
        for _, m in final:
            assert {mk.header.stamp.sec * 10**9 + mk.header.stamp.nanosec for mk in m.markers} == {t_end}
        gt = [m for topic, _, _, m in msgs if topic == f"{prefix}/ground_truth/path"]
        assert len(gt) == 1 and gt[0].header.frame_id.endswith("ground_truth")
        if not prefix:  # a run's map.mcap opened with measurements.mcap (Foxglove): one parent per frame, one root
            parent, _ = _tree(measured + msgs)
            assert {_root(f, parent) for f in parent} == {"map"}


def test_tf_tree_map_odom_camera(stage_dirs, runs):
    """/tf carries map -> odom -> <dataset.json frame_id> at every pose: odom -> camera is the odometry, and the
    chain map -> odom -> camera is the optimized pose of poses.parquet."""
    log = read_log(stage_dirs / "sim")
    res = read_map(runs / "np")
    sensor = log.dataset.get("frame_id", "base_link")
    msgs = _read(runs / "np" / "map.mcap")
    tfs = [m for topic, _, _, m in msgs if topic == "/tf"]
    assert len(tfs) == len(res.poses)
    est, odo = to_matrices(res.poses[POSE_COLUMNS].to_numpy()), to_matrices(log.odometry[POSE_COLUMNS].to_numpy())
    for k in (0, len(tfs) // 2, len(tfs) - 1):
        edges = {(tf.header.frame_id, tf.child_frame_id): _matrix(tf) for tf in tfs[k].transforms}
        assert set(edges) == {("map", "odom"), ("odom", sensor)}
        np.testing.assert_allclose(edges[("odom", sensor)], odo[k], atol=1e-9)
        np.testing.assert_allclose(edges[("map", "odom")] @ edges[("odom", sensor)], est[k], atol=1e-9)
    assert not np.allclose(est[-1], odo[-1], atol=1e-3)  # the optimization moved the map off the odometry


def test_ground_truth_tied_by_the_report_alignment(stage_dirs, runs):
    """/tf_static map -> ground_truth is the inverse of the alignment the report computes (reporting.metrics.alignment);
    through it the ground-truth path lands on the estimate within the report's ATE."""
    log = read_log(stage_dirs / "sim")
    metrics = json.loads((runs / "report" / "metrics.json").read_text())["methods"]
    for path, frame, run, name in ((runs / "np" / "map.mcap", "ground_truth", runs / "np", "np-graph"),
                                   (runs / "report" / "map.mcap", "np-graph/ground_truth", runs / "np", "np-graph"),
                                   (runs / "report" / "map.mcap", "fbf/ground_truth", stage_dirs / "fbf", "fbf"),
                                   (stage_dirs / "sim" / "measurements.mcap", "odom/ground_truth", stage_dirs / "fbf", "fbf")):
        res = read_map(run)  # (fbf-init's poses are the odometry measurements.mcap aligns)
        _, T = alignment(res.poses, log.gt_poses, NpslamConfig().report.align, log.planar)
        assert T is not None and not np.allclose(T, np.eye(4), atol=1e-3)
        msgs = _read(path)
        parent, static = _tree(msgs)
        assert parent[frame] == ("odom" if frame.startswith("odom/") else "map")
        np.testing.assert_allclose(static[frame], np.linalg.inv(T), atol=1e-9)
        topic = f"/{name}/ground_truth/path" if "report" in str(path) else "/ground_truth/path"
        gt_path = next(m for tp, _, _, m in msgs if tp == topic)
        xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z, 1.0] for p in gt_path.poses])
        in_map = (static[frame] @ xyz.T).T[:, :3]
        rms = float(np.sqrt(((in_map - res.poses[["x", "y", "z"]].to_numpy()) ** 2).sum(axis=1).mean()))
        assert rms == pytest.approx(metrics[name]["ate_rmse"], rel=1e-6)


def _objects(cov: np.ndarray | None, var: float | None) -> pd.DataFrame:
    df = pd.DataFrame({"object": [4], "label": ["chair"], "x": [1.0], "y": [2.0], "z": [0.5], "n_measurements": [7],
                       "p_false": [0.125], "p_chair": [0.75], "p_cup": [0.125]})
    if var is not None:
        df["var"] = var
    if cov is not None:
        for name, (i, j) in zip(("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz"),
                                ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), strict=True):
            df[name] = cov[i, j]
    return df


def _one_object_map(small_log, objects: pd.DataFrame, path: Path) -> list:
    res = MapResult(small_log.odometry.copy(), objects, pd.DataFrame({"det": [0], "object": [4]}), method="test")
    write_map_mcap(res, small_log, path)
    return _read(path)


def test_ellipsoid_from_a_known_covariance(small_log, tmp_path):
    """The sphere of /objects and of /objects/scene is the 3-sigma ellipsoid of cov_xx..cov_zz (turned by its
    eigenvectors); without them the isotropic var, without that 0.3 m; the label says class, p_false, n."""
    R = Rotation.from_euler("zyx", [30, 10, -20], degrees=True).as_matrix()
    cov = R @ np.diag([0.04, 0.01, 0.0025]) @ R.T
    for case, objects, want in (("cov", _objects(cov, 0.5), cov), ("var", _objects(None, 0.02), np.eye(3) * 0.02),
                                ("none", _objects(None, None), np.eye(3) * (0.3 / (2 * SIGMA)) ** 2)):
        msgs = _one_object_map(small_log, objects, tmp_path / f"{case}.mcap")
        marker = next(mk for topic, _, _, m in msgs if topic == "/objects" for mk in m.markers if mk.type == 2 and mk.action == 0)
        entity = next(m for topic, _, _, m in msgs if topic == "/objects/scene").entities[0]
        for pose, size in ((marker.pose, marker.scale), (entity.spheres[0].pose, entity.spheres[0].size)):
            q = pose.orientation
            Rm = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
            axes = np.array([size.x, size.y, size.z]) / (2 * SIGMA)  # diameters of the 3-sigma ellipsoid -> sigmas
            np.testing.assert_allclose(Rm @ np.diag(axes**2) @ Rm.T, want, atol=1e-12, err_msg=case)
            assert (pose.position.x, pose.position.y, pose.position.z) == (1.0, 2.0, 0.5)
        text = next(mk.text for topic, _, _, m in msgs if topic == "/objects" for mk in m.markers if mk.type == 9)
        assert text == "chair #4\np_false 0.12, n 7" and entity.texts[0].text == text
        assert {kv.key: kv.value for kv in entity.metadata} == {"class": "chair", "p_class": "0.7500", "p_false": "0.1250",
                                                                "n_measurements": "7"}
    # the same input gives the same bytes
    _one_object_map(small_log, _objects(cov, 0.5), tmp_path / "again.mcap")
    assert (tmp_path / "again.mcap").read_bytes() == (tmp_path / "cov.mcap").read_bytes()


def test_foxglove_channels_decode(runs):
    """The Foxglove channels carry Foxglove's ROS 2 schema names, and mcap-ros2-support's decoder reads them from
    the schema in the file: one entity per object, the ellipsoid and the label."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    res = read_map(runs / "np")
    with open(runs / "np" / "map.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        names = {c.topic: reader.get_summary().schemas[c.schema_id].name for c in reader.get_summary().channels.values()}
        assert names["/objects/scene"] == "foxglove_msgs/msg/SceneUpdate"
        decoded = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/objects/scene"])]
    assert len(decoded) == 1 and [d.type for d in decoded[0].deletions] == [1]
    entities = decoded[0].entities
    assert [int(e.id) for e in entities] == res.objects["object"].tolist()
    for e, (_, row) in zip(entities, res.objects.iterrows(), strict=True):
        assert e.frame_id == "map" and len(e.spheres) == 1 and e.texts[0].text.startswith(f"{row['label']} #{row['object']}")
        assert (e.spheres[0].pose.position.x, e.spheres[0].pose.position.y) == (row["x"], row["y"])


@pytest.fixture(scope="module")
def cabinet_log(shared_data, tmp_path_factory) -> Path:
    """detect-ingest of four cabinet keyframes (a TUM folder of symlinks, tum-fr3 intrinsics, ground-truth odometry)."""
    cabinet = shared_data / "tum_fr3_cabinet_cubeslam"
    root = tmp_path_factory.mktemp("cabinet")
    d = root / "rec"
    for sub in ("rgb", "depth", "detections_yolov2"):
        (d / sub).mkdir(parents=True)
    gt = (cabinet / "truth_cam_poses.txt").read_text().splitlines()
    for new, k in enumerate(range(10, 14)):
        (d / "rgb" / f"{new:04d}_rgb_raw.jpg").symlink_to(cabinet / "rgb" / f"{k:04d}_rgb_raw.jpg")
        (d / "depth" / f"{new:04d}_depth_raw.png").symlink_to(cabinet / "depth" / f"{k:04d}_depth_raw.png")
        shutil.copy(cabinet / "detections_yolov2" / f"{k:04d}_yolo2_0.15.txt", d / "detections_yolov2" / f"{new:04d}_yolo2_0.15.txt")
    (d / "gt.txt").write_text("\n".join(gt[10:14]) + "\n")
    cfg = NpslamConfig.model_validate({"ingest": {"label": "cabinet", "odometry": "groundtruth"}})
    pipeline.detect_ingest(cfg, d, root / "log", intrinsics="tum-fr3", groundtruth=d / "gt.txt")
    return root


def test_detect_ingest_camera_info_depth_annotations(cabinet_log):
    """measurements.mcap of a detect-ingest run: per frame CameraInfo (tum-fr3) and the 16UC1 depth image in
    millimetres in the colour image's frame, and ImageAnnotations with a box and 'class score' per measurement;
    its frames and clock pass the same checks as the maps'."""
    log = read_log(cabinet_log / "log")
    path = cabinet_log / "log" / "measurements.mcap"
    msgs = _check_frames_and_clock(path, log.odometry["stamp"].to_numpy(), root="odom")
    by_topic: dict[str, list] = {}
    for topic, msgtype, t, m in msgs:
        by_topic.setdefault(topic, []).append((msgtype, t, m))
    color = [m for _, _, m in by_topic["/camera/color/image/compressed"]]
    infos = [m for _, _, m in by_topic["/camera/color/camera_info"]]
    depths = [m for _, _, m in by_topic["/camera/aligned_depth_to_color/image_raw"]]
    assert len(color) == len(infos) == len(depths) == len(by_topic["/camera/aligned_depth_to_color/camera_info"]) == 4
    for k, (c, info, dimg) in enumerate(zip(color, infos, depths, strict=True)):
        assert info.header.frame_id == dimg.header.frame_id == c.header.frame_id == log.dataset["frame_id"]
        assert info.header.stamp == dimg.header.stamp == c.header.stamp
        np.testing.assert_allclose(info.k, [535.4, 0, 320.1, 0, 539.2, 247.6, 0, 0, 1])
        assert (info.width, info.height, dimg.width, dimg.height, dimg.encoding) == (640, 480, 640, 480, "16UC1")
        src = cv2.imread(str(cabinet_log / "rec" / "depth" / f"{k:04d}_depth_raw.png"), cv2.IMREAD_UNCHANGED)
        mm = np.frombuffer(dimg.data.tobytes(), "<u2").reshape(480, 640)
        np.testing.assert_allclose(mm, src / 5.0, atol=0.5)  # TUM depth: 5000 per meter
        assert (mm > 0).mean() > 0.5
    anns = [(t, m) for _, t, m in by_topic["/camera/color/annotations"]]
    assert by_topic["/camera/color/annotations"][0][0] == "foxglove_msgs/msg/ImageAnnotations"
    boxes = [(p, tx) for _, m in anns for p, tx in zip(m.points, m.texts, strict=True)]
    assert len(boxes) == len(log.measurements) >= 3
    for (p, tx), (_, row) in zip(boxes, log.measurements.iterrows(), strict=True):
        assert p.type == 2 and len(p.points) == 4
        assert (p.points[0].x, p.points[0].y, p.points[2].x, p.points[2].y) == (row["x1"], row["y1"], row["x2"], row["y2"])
        assert tx.text == f"cabinet {row['score']:.2f}"
    _, static = _tree(msgs)  # the odometry is the ground truth here: the alignment is the identity
    np.testing.assert_allclose(static["odom/ground_truth"], np.eye(4), atol=1e-9)

"""detect-ingest on the real recordings in ../shared/data, the detection formats, bad input, MCAP in and out."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from helpers import write_cabinet_mcap
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from npslam_cli import pipeline
from npslam_cli.cli import app
from npslam_cli.config import IngestConfig, NpslamConfig
from npslam_cli.core.geometry import POSE_COLUMNS, sensor_to_world, to_matrices
from npslam_cli.io.artifacts import read_log, read_tum
from npslam_cli.io.mcap import typestore
from npslam_cli.sources.ingest import Frame, constant
from npslam_cli.sources.ingest.build import ingest
from npslam_cli.sources.ingest.detections import COCO80, COCO91, read_detections

CAB = "tum_fr3_cabinet_cubeslam"
LOH = "tum_fr3_long_office_household"


def _world(log) -> np.ndarray:
    m = log.measurements
    T = to_matrices(log.gt_poses.set_index("frame").loc[m["frame"]][POSE_COLUMNS].to_numpy())
    return sensor_to_world(T, m[["x", "y", "z"]].to_numpy())


@pytest.fixture(scope="module")
def cabinet(shared_data) -> Path:
    return shared_data / CAB


@pytest.fixture(scope="module")
def cabinet_ingest(cabinet):
    cfg = IngestConfig(label="cabinet", odometry="groundtruth")
    return ingest(cabinet, cfg, intrinsics="tum-fr3", groundtruth=cabinet / "truth_cam_poses.txt")


def test_cabinet_centroids(cabinet_ingest):
    """51 YOLOv2 boxes of one cabinet: at least 45 measurements, spread under 0.15 m in the world."""
    s = cabinet_ingest.summary
    assert s["frames"] == 58 and s["detections_in"] == 51 and s["measurements_out"] >= 45
    w = _world(cabinet_ingest.log)
    assert float(np.sqrt(w.var(axis=0).sum())) < 0.15  # RMS distance to the mean, stricter than per axis
    assert (cabinet_ingest.log.measurements["n_points"] >= IngestConfig().min_points).all()


def test_cabinet_run_ends_with_one_object(cabinet, cabinet_ingest, tmp_path):
    """ingest -> run: exactly one object, within 0.3 m of the ingest centroids' mean (hard counts:
    YOLOv2's scores at its 0.15 threshold are not probabilities, see the README)."""
    cfg = NpslamConfig.model_validate({"ingest": {"label": "cabinet", "odometry": "groundtruth"},
                                       "optimize": {"soft_counts": False}})
    pipeline.detect_ingest(cfg, cabinet, tmp_path / "log", intrinsics="tum-fr3",
                           groundtruth=cabinet / "truth_cam_poses.txt")
    summary = pipeline.run(cfg, tmp_path / "run", tmp_path / "log", ("ol", "np-graph"))
    objs = summary.results["np-graph"].objects
    assert len(objs) == 1 and objs["label"].iloc[0] == "cabinet"
    mean = _world(cabinet_ingest.log).mean(axis=0)
    assert np.linalg.norm(objs[["x", "y", "z"]].to_numpy()[0] - mean) < 0.3
    assert (tmp_path / "run" / "report" / "report.html").exists()


def test_config_settings_are_the_arguments(cabinet, cabinet_ingest):
    """ingest.intrinsics / groundtruth / groundtruth_objects as settings do what the arguments do; the surveyed
    cuboid becomes ground_truth/objects and, the one cabinet being the only true object, every gt_object."""
    cfg = IngestConfig(label="cabinet", odometry="groundtruth", intrinsics="tum-fr3",
                       groundtruth=str(cabinet / "truth_cam_poses.txt"),
                       groundtruth_objects=str(cabinet / "truth_objects_benchun123.txt"))
    res = ingest(cabinet, cfg)
    cols = list(cabinet_ingest.log.measurements.columns)
    pd.testing.assert_frame_equal(res.log.measurements[cols], cabinet_ingest.log.measurements)
    assert (res.log.measurements["gt_object"] == 0).all() and res.summary["ground_truth_objects"] == 1
    assert res.log.gt_objects is not None and res.log.gt_objects["label"].tolist() == ["cabinet"]
    assert cabinet_ingest.log.gt_objects is None and "gt_object" not in cabinet_ingest.log.measurements.columns


@pytest.fixture(scope="module")
def office(shared_data):
    d = shared_data / LOH
    return d, ingest(d, IngestConfig(odometry="groundtruth"), intrinsics="tum-fr3", groundtruth=d / "groundtruth.txt")


def test_office_centroids_inside_their_boxes(office):
    """Every kept centroid re-projects inside its box, at a depth within the box's depth range."""
    folder, res = office
    m = res.log.measurements
    assert res.summary["frames"] == 2 and len(m) >= 8
    fx, fy, cx, cy = 535.4, 539.2, 320.1, 247.6
    depths = {f.index: f.load_depth() for f in res.recording.frames}
    for r in m.itertuples():
        u, v = fx * r.x / r.z + cx, fy * r.y / r.z + cy
        assert r.x1 <= u <= r.x2 and r.y1 <= v <= r.y2
        box = depths[r.frame][int(r.y1):int(np.ceil(r.y2)), int(r.x1):int(np.ceil(r.x2))]
        valid = box[box > 0]
        assert valid.min() <= r.z <= valid.max()


def test_office_plausible_positions(office):
    """The left chair's seat height, the books on the desk, the bottles on the desk and the shelf."""
    _, res = office
    m = res.log.measurements.assign(**dict(zip(("wx", "wy", "wz"), _world(res.log).T, strict=True)))
    left = m[(m["label"] == "chair") & (m["x"] < 0)]
    assert len(left) == 2 and left["wz"].between(0.3, 0.8).all()  # a seat and back, above the floor (z = 0)
    assert np.linalg.norm(np.ptp(left[["wx", "wy", "wz"]].to_numpy(), axis=0)) < 0.15  # the same chair in both frames
    books = m[m["label"] == "book"]
    assert len(books) >= 2 and books["wz"].between(0.65, 1.0).all()  # the desk top is at about 0.7 m
    bottles = m[m["label"] == "bottle"]
    assert len(bottles) >= 2 and bottles["wz"].between(0.75, 1.5).all()
    assert set(m["label"]) <= {"chair", "book", "bottle"}


def _frames(n: int) -> list[Frame]:
    return [Frame(k, 100.0 + k, constant(None), constant(None)) for k in range(n)]


def test_detection_formats_agree(cabinet, tmp_path):
    """The CubeSLAM boxes rewritten as YOLO (pixels and normalised), COCO JSON and CSV read back the same."""
    frames = _frames(58)
    ref, _, n, fmt = read_detections(cabinet / "detections_yolov2", frames, None, "coco80", "tv", 0.02, 640, 480)
    assert fmt == "cubeslam-txt" and n == 51 and ref["x1"].min() >= 0
    yolo, yolo_n, coco = tmp_path / "yolo", tmp_path / "yolo_norm", []
    yolo.mkdir()
    yolo_n.mkdir()
    tv = COCO80.index("tv")
    for r in ref.itertuples():
        w, h = r.x2 - r.x1, r.y2 - r.y1
        (yolo / f"{r.frame:04d}.txt").write_text(f"{tv} {r.x1} {r.y1} {w} {h} {r.score}\n")
        (yolo_n / f"{r.frame:04d}.txt").write_text(
            f"{tv} {(r.x1 + w / 2) / 640} {(r.y1 + h / 2) / 480} {w / 640} {h / 480} {r.score}\n")
        coco.append({"image_id": int(r.frame), "category_id": next(k for k, v in COCO91.items() if v == "tv"),
                     "bbox": [r.x1, r.y1, w, h], "score": r.score})
    (tmp_path / "d.json").write_text(json.dumps(coco))
    ref.assign(stamp=100.0 + ref["frame"]).drop(columns="frame").to_csv(tmp_path / "d.csv", index=False)
    for path, want in ((yolo, "yolo-txt"), (yolo_n, "yolo-txt"), (tmp_path / "d.json", "coco-json"),
                       (tmp_path / "d.csv", "table")):
        got, dropped, _, fmt = read_detections(path, frames, None, "coco80", "x", 0.02, 640, 480)
        assert fmt == want and not sum(dropped.values())
        pd.testing.assert_frame_equal(got, ref, atol=1e-6, check_dtype=False)


def _small_tum(cabinet: Path, folder: Path, frames: range) -> None:
    """A TUM folder of a few cabinet keyframes (symlinks), their boxes and ground truth rows."""
    for sub in ("rgb", "depth", "detections_yolov2"):
        (folder / sub).mkdir(parents=True)
    gt = (cabinet / "truth_cam_poses.txt").read_text().splitlines()
    rows = []
    for new, k in enumerate(frames):
        (folder / "rgb" / f"{new:04d}_rgb_raw.jpg").symlink_to(cabinet / "rgb" / f"{k:04d}_rgb_raw.jpg")
        (folder / "depth" / f"{new:04d}_depth_raw.png").symlink_to(cabinet / "depth" / f"{k:04d}_depth_raw.png")
        det = cabinet / "detections_yolov2" / f"{k:04d}_yolo2_0.15.txt"
        shutil.copy(det, folder / "detections_yolov2" / f"{new:04d}_yolo2_0.15.txt")
        rows.append(gt[k])
    (folder / "gt.txt").write_text("\n".join(rows) + "\n")


def test_bad_recordings_are_counted(cabinet, tmp_path):
    """A missing depth frame, a box outside the image, an all-zero depth box, a detection for a frame
    that does not exist: each skipped with its reason; the rest is ingested."""
    d = tmp_path / "rec"
    _small_tum(cabinet, d, range(0, 5))
    (d / "depth" / "0001_depth_raw.png").unlink()
    (d / "detections_yolov2" / "0002_yolo2_0.15.txt").write_text("700 500 30 30 0.5\n")
    depth = cv2.imread(str(cabinet / "depth" / "0003_depth_raw.png"), cv2.IMREAD_UNCHANGED)
    depth[:, :] = 0
    (d / "depth" / "0003_depth_raw.png").unlink()
    cv2.imwrite(str(d / "depth" / "0003_depth_raw.png"), depth)
    (d / "detections_yolov2" / "0009_yolo2_0.15.txt").write_text("100 100 50 50 0.5\n")
    res = ingest(d, IngestConfig(label="cabinet", odometry="groundtruth"), intrinsics="tum-fr3", groundtruth=d / "gt.txt")
    s = res.summary
    assert s["detections_in"] == 6 and s["measurements_out"] == 2
    assert s["dropped"] == {"no depth image for the frame": 1, "box outside the image": 1,
                            "too few valid depth points in the box": 1, "detection for a frame that does not exist": 1}
    # an unknown class id is counted too
    (d / "detections_yolov2" / "0000_yolo2_0.15.txt").unlink()
    yolo = d / "yolo"
    shutil.copytree(d / "detections_yolov2", yolo)
    for f in yolo.glob("*.txt"):
        f.write_text("".join(f"56 {ln}\n" for ln in f.read_text().splitlines()))
    (yolo / "0004_yolo2_0.15.txt").write_text("56 175 24 385 373 0.4\n99 175 24 385 373 0.4\n")
    res = ingest(d, IngestConfig(odometry="groundtruth"), detections=yolo, intrinsics="tum-fr3", groundtruth=d / "gt.txt")
    assert res.summary["dropped"]["unknown class id"] == 1 and set(res.log.measurements["label"]) == {"chair"}


@pytest.mark.parametrize("case", ["no intrinsics", "bad detections", "ground truth rows"])
def test_bad_recordings_one_line_error(cabinet, tmp_path, case):
    """Where nothing sensible can be done: one line on stderr naming the file, exit code 1."""
    d = tmp_path / "rec"
    _small_tum(cabinet, d, range(0, 3))
    args = ["detect-ingest", str(d), str(tmp_path / "out"), "--label", "cabinet", "--groundtruth", str(d / "gt.txt"),
            "--odometry", "groundtruth", "--intrinsics", "tum-fr3"]
    if case == "no intrinsics":
        args = args[:-2]
    elif case == "bad detections":
        (d / "detections_yolov2" / "0001_yolo2_0.15.txt").write_text("1 2 3\n")
    else:
        (d / "gt.txt").write_text((d / "gt.txt").read_text().splitlines()[0] + "\n")
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 1, r.output
    assert len(r.output.strip().splitlines()) == 1 and r.output.startswith("npslam: error: ")
    assert not (tmp_path / "out").exists()


def _cabinet_mcap(cabinet: Path, path: Path, frames: range, color: str = "rgb8", depth_enc: str = "16UC1") -> None:
    """The cabinet keyframes `frames` as a ROS 2 recording (helpers.write_cabinet_mcap), timed and posed by their ground truth."""
    gt = read_tum(cabinet / "truth_cam_poses.txt")[["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(dtype=float)
    write_cabinet_mcap(cabinet, path, [(k, gt[k]) for k in frames], color, depth_enc)


@pytest.mark.parametrize(("color", "depth_enc"), [("rgb8", "16UC1"), ("jpeg", "32FC1")])
def test_mcap_recording_gives_the_same_measurements(cabinet, tmp_path, color, depth_enc):
    """The same keyframes through a TUM folder and through a ROS 2 MCAP recording: identical measurements."""
    frames = range(10, 22)
    _small_tum(cabinet, tmp_path / "tum", frames)
    _cabinet_mcap(cabinet, tmp_path / "rec.mcap", frames, color, depth_enc)
    a = ingest(tmp_path / "tum", IngestConfig(label="cabinet", odometry="groundtruth"), intrinsics="tum-fr3",
               groundtruth=tmp_path / "tum" / "gt.txt")
    b = ingest(tmp_path / "rec.mcap", IngestConfig(), groundtruth=tmp_path / "tum" / "gt.txt")
    assert b.summary["odometry"] == "recording" and len(a.log.measurements) == len(b.log.measurements) >= 10
    cols = ["frame", "label", "x", "y", "z", "n_points", "x1", "y1", "x2", "y2"]
    pd.testing.assert_frame_equal(a.log.measurements[cols], b.log.measurements[cols], atol=1e-5)
    np.testing.assert_allclose(a.log.odometry[POSE_COLUMNS].to_numpy(), b.log.odometry[POSE_COLUMNS].to_numpy(),
                               atol=1e-6)


def test_ingest_output_and_mcap(cabinet, tmp_path):
    """The stage's folder: a valid log, a summary, and measurements.mcap with the image, one box
    marker per measurement and a point cloud per frame (read back by rosbags)."""
    d = tmp_path / "rec"
    _small_tum(cabinet, d, range(0, 6))
    cfg = NpslamConfig.model_validate({"ingest": {"label": "cabinet", "odometry": "groundtruth"}})
    pipeline.detect_ingest(cfg, d, tmp_path / "out", intrinsics="tum-fr3", groundtruth=d / "gt.txt")
    log = read_log(tmp_path / "out")
    summary = json.loads((tmp_path / "out" / "ingest_summary.json").read_text())
    assert summary["measurements_out"] == len(log.measurements) and log.gt_poses is not None
    topics: dict[str, int] = {}
    boxes = 0
    with AnyReader([tmp_path / "out" / "measurements.mcap"], default_typestore=typestore()) as r:
        for c, _, raw in r.messages():
            topics[c.topic] = topics.get(c.topic, 0) + 1
            if c.topic == "/camera/color/detections":
                boxes += 1
            if c.topic == "/detections/points":
                msg = r.deserialize(raw, c.msgtype)
                assert msg.point_step == 16
    assert topics["/camera/color/image/compressed"] == 6 and topics["/detections/points"] == 6
    assert boxes == len(log.measurements)
    r2 = CliRunner().invoke(app, ["detect-ingest", str(d), str(tmp_path / "out"), "--intrinsics", "tum-fr3"])
    assert r2.exit_code == 1 and "exists" in r2.output
    # same input and config: the same bytes (frames run on threads, the output keeps frame order)
    pipeline.detect_ingest(cfg, d, tmp_path / "again", intrinsics="tum-fr3", groundtruth=d / "gt.txt")
    for f in ("measurements.parquet", "odometry.parquet", "dataset.json", "ground_truth/poses.parquet"):
        assert (tmp_path / "out" / f).read_bytes() == (tmp_path / "again" / f).read_bytes(), f


def test_rgbd_odometry_on_keyframes(cabinet, tmp_path):
    """RGB-D visual odometry (ORB + PnP guess, open3d refinement) over a few keyframes tracks the ground truth."""
    from npslam_cli.reporting.metrics import trajectory_errors

    d = tmp_path / "rec"
    _small_tum(cabinet, d, range(0, 8))
    res = ingest(d, IngestConfig(label="cabinet", odometry="rgbd"), intrinsics="tum-fr3", groundtruth=d / "gt.txt")
    assert res.summary["odometry"] == "rgbd"
    assert res.summary["odometry_failed_steps"] == []  # open3d converges on every step here: no fallback
    err = trajectory_errors(res.log.odometry, res.log.gt_poses)
    assert err["aligned"] == "se3" and err["ate_rmse"] < 0.1


def test_tum_lists_intrinsics_file_and_odometry_file(shared_data, tmp_path):
    """The rgb.txt/depth.txt layout, intrinsics from intrinsics.yaml and --odometry FILE give what the
    rgb/ depth/ layout, --intrinsics tum-fr3 and --odometry groundtruth give."""
    src = shared_data / LOH
    d = tmp_path / "tum"
    for sub in ("rgb", "depth"):
        (d / sub).mkdir(parents=True)
        for f in (src / sub).iterdir():
            (d / sub / f.name).symlink_to(f)
    (d / "yolo_txts").symlink_to(src / "yolo_txts")
    rgb = sorted(p.name for p in (src / "rgb").iterdir())
    dep = sorted(p.name for p in (src / "depth").iterdir())
    (d / "rgb.txt").write_text("# color images\n" + "".join(f"{n[:-4]} rgb/{n}\n" for n in rgb))
    (d / "depth.txt").write_text("# depth images\n" + "".join(f"{n[:-4]} depth/{n}\n" for n in dep))
    (d / "intrinsics.yaml").write_text("fx: 535.4\nfy: 539.2\ncx: 320.1\ncy: 247.6\n")
    a = ingest(src, IngestConfig(odometry="groundtruth"), intrinsics="tum-fr3", groundtruth=src / "groundtruth.txt")
    b = ingest(d, IngestConfig(odometry=str(src / "groundtruth.txt")), groundtruth=src / "groundtruth.txt")
    assert b.summary["odometry"] == str(src / "groundtruth.txt")
    pd.testing.assert_frame_equal(a.log.measurements, b.log.measurements)
    np.testing.assert_allclose(a.log.odometry[POSE_COLUMNS].to_numpy(), b.log.odometry[POSE_COLUMNS].to_numpy(), atol=1e-9)


@pytest.mark.parametrize("case", ["empty rgb folder", "truncated mcap", "not an mcap", "missing"])
def test_unreadable_recordings_one_line_error(tmp_path, case):
    """Recordings that cannot be read at all: one line naming the file, exit code 1, no output folder."""
    if case == "empty rgb folder":
        rec = tmp_path / "rec"
        (rec / "rgb").mkdir(parents=True)
        (rec / "depth").mkdir()
    elif case == "truncated mcap":
        rec = tmp_path / "rec.mcap"
        rec.write_bytes(b"\x89MCAP0\r\n")
    elif case == "not an mcap":
        rec = tmp_path / "rec.mcap"
        rec.write_bytes(bytes(range(256)))
    else:
        rec = tmp_path / "nope"
    r = CliRunner().invoke(app, ["detect-ingest", str(rec), str(tmp_path / "out"), "--intrinsics", "tum-fr3"])
    assert r.exit_code == 1, r.output
    assert len(r.output.strip().splitlines()) == 1 and str(rec) in r.output
    assert not (tmp_path / "out").exists()

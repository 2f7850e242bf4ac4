"""Test helpers: the shared data folder and fabricators of poses and measurement logs with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import POSE_COLUMNS, planar, to_matrices, world_to_sensor
from npslam_cli.io.artifacts import MeasurementLog
from npslam_cli.io.checks import check_log

# ../shared/data beside the checkout (CI lays it there too); tests and benchmarks read the real data from here
SHARED_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def pose_table(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, dt: float = 0.1) -> pd.DataFrame:
    """Planar poses as a pose table (`frame, stamp, x y z qx qy qz qw`), frames 0.. at `dt` apart."""
    df = pd.DataFrame(planar(np.asarray(x, float), np.asarray(y, float), np.asarray(yaw, float)), columns=POSE_COLUMNS)
    df.insert(0, "stamp", np.arange(len(df)) * dt)
    df.insert(0, "frame", np.arange(len(df), dtype=np.int64))
    return df


def straight_poses(n: int, step: float = 0.1, y: float = 0.0) -> pd.DataFrame:
    """n poses along +x, `step` apart, heading 0."""
    return pose_table(np.arange(n) * step, np.full(n, y), np.zeros(n))


def out_and_back(n: int, step: float = 0.1, gap: float = 2.0) -> pd.DataFrame:
    """n poses out along +x, then n back along y = gap (heading pi): a place seen in two passes."""
    x = np.arange(n) * step
    return pose_table(np.concatenate([x, x[::-1]]), np.concatenate([np.zeros(n), np.full(n, gap)]),
                      np.concatenate([np.zeros(n), np.full(n, np.pi)]))


def fabricate_log(poses: pd.DataFrame, objects: np.ndarray, labels: list[str], max_range: float = 3.0,
                  sigma: float = 0.1, odometry: pd.DataFrame | None = None, score: float = 0.9,
                  rng: np.random.Generator | None = None) -> MeasurementLog:
    """A planar measurement log: every object within `max_range` of a true pose is detected once per frame at
    its true offset (plus N(0, sigma^2) noise when `rng` is given). `odometry` (default: the true poses) is
    what the log's odometry says; the ground truth is `poses` and `objects` (ids 0..K-1, `labels`)."""
    objects = np.asarray(objects, float)
    world = np.column_stack([objects[:, :2], np.zeros(len(objects))])
    T = to_matrices(poses[POSE_COLUMNS].to_numpy(float))
    rows = []
    for t in range(len(poses)):
        near = np.flatnonzero(np.linalg.norm(world[:, :2] - T[t, :2, 3], axis=1) <= max_range)
        if not len(near):
            continue
        o = world_to_sensor(np.repeat(T[t][None], len(near), axis=0), world[near])
        if rng is not None:
            o[:, :2] += rng.normal(0.0, sigma, (len(near), 2))
        for k, off in zip(near.tolist(), o, strict=True):
            rows.append({"frame": int(poses["frame"].iloc[t]), "stamp": float(poses["stamp"].iloc[t]), "label": labels[k],
                         "score": score, "x": float(off[0]), "y": float(off[1]), "z": 0.0, "gt_object": k})
    meas = pd.DataFrame(rows)
    meas.insert(0, "det", np.arange(len(meas), dtype=np.int64))
    meas["gt_object"] = meas["gt_object"].astype(np.int64)
    gt_objects = pd.DataFrame({"object": np.arange(len(objects), dtype=np.int64), "label": labels,
                               "x": world[:, 0], "y": world[:, 1], "z": 0.0})
    dataset = {"planar": True, "classes": sorted(set(labels)), "source": "fabricated",
               "noise": {"odom_sigma_xy": 0.02, "odom_sigma_theta": 0.01, "meas_sigma": sigma}}
    log = MeasurementLog(meas, (odometry if odometry is not None else poses).copy(), dataset, poses.copy(), gt_objects)
    return check_log(log, Path("fabricated"))


def drifted(poses: pd.DataFrame, start: int, stop: int, dx: float) -> pd.DataFrame:
    """The poses as a drifting dead reckoning would have them: x off by 0 up to frame `start`, then by a share
    growing linearly to `dx` at frame `stop`, and by `dx` after it (the headings stay true)."""
    out = poses.copy()
    ramp = np.clip((np.arange(len(out)) - start) / max(stop - start, 1), 0.0, 1.0)
    out["x"] = out["x"] + dx * ramp
    return out


def copy_folders(src: Path, dst: Path, *names: str) -> Path:
    """Copies of the stage folders `names` of `src` in `dst` (side by side, as their manifests record them)."""
    import shutil

    for name in names:
        shutil.copytree(Path(src) / name, Path(dst) / name)
    return Path(dst)


def npslam_command() -> list[str]:
    """The installed `npslam` beside this interpreter (the venv's), else the one on PATH, else the app via -c."""
    import shutil
    import sys

    exe = Path(sys.executable).with_name("npslam")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("npslam")
    return [found] if found else [sys.executable, "-c", "from npslam_cli.cli import app; app()"]


def _image_msg(stamp: dict, frame_id: str, arr: np.ndarray, enc: str) -> dict:
    h, w = arr.shape[:2]
    return {"header": {"stamp": stamp, "frame_id": frame_id}, "height": h, "width": w, "encoding": enc,
            "is_bigendian": 0, "step": arr.strides[0], "data": arr.tobytes()}


def write_cabinet_mcap(cabinet: Path, path: Path, frames: list[tuple[int, np.ndarray]], color: str = "rgb8",
                       depth_enc: str = "16UC1") -> Path:
    """Cabinet keyframes as a ROS 2 recording, as a driver writes one: colour Image rgb8 (or CompressedImage
    JPEG), depth 16UC1 (or 32FC1 meters), CameraInfo, Detection2DArray and Odometry per frame. `frames`:
    (keyframe index, TUM row `stamp x y z qx qy qz qw`) in recording order; a keyframe may repeat."""
    import cv2
    from mcap_ros2.writer import Writer

    from npslam_cli.io.mcap import msgdef

    cam = "camera_color_optical_frame"
    images: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    with open(path, "wb") as f:
        w = Writer(f)
        sch = {n: w.register_msgdef(n, msgdef(n)) for n in (
            "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo",
            "vision_msgs/msg/Detection2DArray", "nav_msgs/msg/Odometry")}
        for k, row in frames:
            if k not in images:
                rgb = cv2.cvtColor(cv2.imread(str(cabinet / "rgb" / f"{k:04d}_rgb_raw.jpg")), cv2.COLOR_BGR2RGB)
                depth = cv2.imread(str(cabinet / "depth" / f"{k:04d}_depth_raw.png"), cv2.IMREAD_UNCHANGED)
                if depth_enc == "32FC1":
                    depth = np.ascontiguousarray(depth.astype(np.float32) / 5000.0)
                images[k] = (rgb, depth)
            rgb, depth = images[k]
            ns = int(round(float(row[0]) * 1e9))
            st = {"sec": ns // 10**9, "nanosec": ns % 10**9}
            hdr = {"stamp": st, "frame_id": cam}
            if color == "jpeg":
                jpg = (cabinet / "rgb" / f"{k:04d}_rgb_raw.jpg").read_bytes()
                w.write_message("/camera/color/image_raw/compressed", sch["sensor_msgs/msg/CompressedImage"],
                                {"header": hdr, "format": "jpeg", "data": jpg}, log_time=ns, publish_time=ns)
            else:
                w.write_message("/camera/color/image_raw", sch["sensor_msgs/msg/Image"], _image_msg(st, cam, rgb, "rgb8"),
                                log_time=ns, publish_time=ns)
            w.write_message("/camera/aligned_depth_to_color/image_raw", sch["sensor_msgs/msg/Image"],
                            _image_msg(st, cam, depth, depth_enc), log_time=ns, publish_time=ns)
            w.write_message("/camera/color/camera_info", sch["sensor_msgs/msg/CameraInfo"], {
                "header": hdr, "height": 480, "width": 640, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                "k": [535.4, 0, 320.1, 0, 539.2, 247.6, 0, 0, 1], "r": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                "p": [535.4, 0, 320.1, 0, 0, 539.2, 247.6, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}},
                log_time=ns, publish_time=ns)
            dets = []
            det = cabinet / "detections_yolov2" / f"{k:04d}_yolo2_0.15.txt"
            for line in (det.read_text().splitlines() if det.exists() else []):
                x, y, bw, bh, score = (float(v) for v in line.split())
                x, y = x - 1, y - 1  # CubeSLAM's boxes are 1-based
                dets.append({"header": hdr, "id": "",
                             "results": [{"hypothesis": {"class_id": "cabinet", "score": score},
                                          "pose": {"pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                                            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                                                   "covariance": [0.0] * 36}}],
                             "bbox": {"center": {"position": {"x": x + bw / 2, "y": y + bh / 2}, "theta": 0.0},
                                      "size_x": bw, "size_y": bh}})
            w.write_message("/detections", sch["vision_msgs/msg/Detection2DArray"],
                            {"header": hdr, "detections": dets}, log_time=ns, publish_time=ns)
            zero = {"x": 0.0, "y": 0.0, "z": 0.0}
            w.write_message("/odom", sch["nav_msgs/msg/Odometry"], {
                "header": {"stamp": st, "frame_id": "odom"}, "child_frame_id": cam,
                "pose": {"pose": {"position": {"x": float(row[1]), "y": float(row[2]), "z": float(row[3])},
                                  "orientation": {"x": float(row[4]), "y": float(row[5]), "z": float(row[6]),
                                                  "w": float(row[7])}}, "covariance": [0.0] * 36},
                "twist": {"twist": {"linear": zero, "angular": zero}, "covariance": [0.0] * 36}},
                log_time=ns, publish_time=ns)
        w.finish()
    return path

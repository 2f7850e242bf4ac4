"""`npslam import`: a 3D detection table and a trajectory (TUM, KITTI, EuRoC, a ROS 1 bag, a rosbag2 folder) to a
measurement log. The fixture is real: the TUM fr3/cabinet keyframe trajectory, and the surveyed cabinet seen from each
keyframe as a 3D detector would report it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from helpers import SHARED_DATA
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from npslam_cli.cli import app
from npslam_cli.config import ImportConfig
from npslam_cli.core.geometry import POSE_COLUMNS, to_matrices
from npslam_cli.io.artifacts import read_log, read_tum
from npslam_cli.sources.trajectories import read_trajectory

CAB = SHARED_DATA / "tum_fr3_cabinet_cubeslam"
runner = CliRunner()
pytestmark = pytest.mark.skipif(not CAB.is_dir(), reason="needs ../shared/data/tum_fr3_cabinet_cubeslam")
# T_body_sensor of the sensor-frame tests: 0.1, -0.2, 0.3 m and a quarter turn about z
T_BS = (0.1, -0.2, 0.3, *Rotation.from_euler("z", 90, degrees=True).as_quat())
COV = np.diag([0.01, 0.04, 0.09])


def _matrix(pose: tuple[float, ...]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_quat(pose[3:]).as_matrix(), pose[:3]
    return T


def _cabinet() -> np.ndarray:
    return np.loadtxt(CAB / "truth_objects_benchun123.txt")[:3]


def _detections(folder: Path, sensor: tuple[float, ...] | None = None, cov: str = "cov") -> Path:
    """The cabinet's centre in each keyframe's camera (or, with `sensor`, in a sensor at T_body_sensor on it)."""
    poses = read_tum(CAB / "truth_cam_poses.txt")
    T = to_matrices(poses[POSE_COLUMNS].to_numpy(float))
    if sensor is not None:
        T = T @ _matrix(sensor)
    p = np.einsum("nji,nj->ni", T[:, :3, :3], _cabinet()[None] - T[:, :3, 3])  # R^T (p_world - t)
    table = pd.DataFrame({"stamp": poses["stamp"], "label": "cabinet", "score": 0.8, "x": p[:, 0], "y": p[:, 1],
                          "z": p[:, 2]})
    if cov == "cov":
        table["cov"] = " ".join(map(str, COV.ravel()))
    elif cov == "six":
        table = table.assign(cov_xx=0.01, cov_xy=0.0, cov_xz=0.0, cov_yy=0.04, cov_yz=0.0, cov_zz=0.09)
    path = folder / "detections.csv"
    table.to_csv(path, index=False)
    return path


def _import(*args: object) -> str:
    r = runner.invoke(app, ["import", *map(str, args)])
    assert r.exit_code == 0, r.output
    return r.output


def _world(log) -> np.ndarray:
    """Each measurement carried into the world by its frame's pose."""
    T = to_matrices(log.odometry.set_index("frame").loc[log.measurements["frame"], POSE_COLUMNS].to_numpy(float))
    xyz = log.measurements[["x", "y", "z"]].to_numpy(float)
    return np.einsum("nij,nj->ni", T[:, :3, :3], xyz) + T[:, :3, 3]


def test_import_puts_every_detection_on_the_cabinet_with_provenance(tmp_path):
    """A TUM trajectory and the table: one frame per stamp, each measurement back on the surveyed centre, the
    covariance kept, the ground truth interpolated; manifest.json hashes both files, config.yaml repeats it."""
    dets = _detections(tmp_path)
    out = tmp_path / "log"
    _import(dets, CAB / "truth_cam_poses.txt", out, "--groundtruth", CAB / "truth_cam_poses.txt")
    log = read_log(out)
    assert len(log.odometry) == 58 and len(log.measurements) == 58 and log.dataset["classes"] == ["cabinet"]
    assert np.abs(_world(log) - _cabinet()).max() < 1e-6
    assert np.allclose(np.stack(log.measurements["cov"].to_list()), COV.ravel())
    assert log.gt_poses is not None and len(log.gt_poses) == 58
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stage"] == "import" and len(manifest["inputs"]) == 2
    assert yaml.safe_load((out / "config.yaml").read_text()) == {"imports": ImportConfig().model_dump(mode="json")}
    again = tmp_path / "again"
    _import(dets, CAB / "truth_cam_poses.txt", again, "--groundtruth", CAB / "truth_cam_poses.txt", "-c", out / "config.yaml")
    for name in ("measurements.parquet", "odometry.parquet", "dataset.json"):
        assert (again / name).read_bytes() == (out / name).read_bytes()
    assert (out / "import_summary.json").is_file() and (out / "measurements.mcap").is_file()


def test_sensor_to_body_carries_centroids_and_covariances_into_the_body_frame(tmp_path):
    """Detections in a sensor mounted at T_body_sensor, with the six cov_* columns: after import each one is on the
    cabinet in the world, and its covariance is R cov R^T."""
    dets = _detections(tmp_path, sensor=T_BS, cov="six")
    _import(dets, CAB / "truth_cam_poses.txt", tmp_path / "log", "--sensor-to-body", ",".join(map(str, T_BS)))
    log = read_log(tmp_path / "log")
    assert np.abs(_world(log) - _cabinet()).max() < 1e-6
    R = _matrix(T_BS)[:3, :3]
    assert np.allclose(np.stack(log.measurements["cov"].to_list()).reshape(-1, 3, 3), R @ COV @ R.T)
    assert log.dataset["frame_id"] == "base_link"


def _write_kitti(tum: pd.DataFrame, folder: Path) -> Path:
    from evo.tools import file_interface

    from npslam_cli.reporting.evo_results import evo_traj

    folder.mkdir()
    file_interface.write_kitti_poses_file(folder / "poses.txt", evo_traj(tum))
    np.savetxt(folder / "times.txt", tum["stamp"].to_numpy(), fmt="%.9f")
    return folder / "poses.txt"


def _write_euroc(tum: pd.DataFrame, path: Path) -> Path:
    head = "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"
    rows = [f"{int(round(r.stamp * 1e9))},{r.x!r},{r.y!r},{r.z!r},{r.qw!r},{r.qx!r},{r.qy!r},{r.qz!r}"
            for r in tum.itertuples()]
    path.write_text("\n".join([head, *rows]) + "\n")
    return path


def _pose_msgs(tum: pd.DataFrame, ts, ros1: bool) -> list[tuple[int, object]]:
    t = ts.types
    msgs = []
    for r in tum.itertuples():
        ns = int(round(r.stamp * 1e9))
        stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        header = t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="map") if ros1 else \
            t["std_msgs/msg/Header"](stamp=stamp, frame_id="map")
        pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=r.x, y=r.y, z=r.z),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=r.qx, y=r.qy, z=r.qz, w=r.qw))
        msgs.append((ns, t["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)))
    return msgs


def write_ros1_bag(tum: pd.DataFrame, path: Path, topics: tuple[str, ...] = ("/camera_pose",)) -> Path:
    """The trajectory as geometry_msgs/PoseStamped on each of `topics` of a ROS 1 bag (rosbags' writer)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as w:
        for topic in topics:
            conn = w.add_connection(topic, "geometry_msgs/msg/PoseStamped", typestore=ts)
            for ns, msg in _pose_msgs(tum, ts, ros1=True):
                w.write(conn, ns, ts.serialize_ros1(msg, "geometry_msgs/msg/PoseStamped"))
    return path


def write_rosbag2(tum: pd.DataFrame, path: Path) -> Path:
    """The trajectory as geometry_msgs/PoseStamped in a rosbag2 folder (sqlite3, rosbags' writer)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=8) as w:
        conn = w.add_connection("/camera_pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        for ns, msg in _pose_msgs(tum, ts, ros1=False):
            w.write(conn, ns, ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
    return path


def test_every_trajectory_format_reads_the_same_poses(tmp_path):
    """KITTI (with times.txt), EuRoC, a ROS 1 bag and a rosbag2 folder of the cabinet trajectory read as its TUM file;
    `npslam import` from the bags gives the TUM import's odometry."""
    tum = read_tum(CAB / "truth_cam_poses.txt")
    files = {"kitti": _write_kitti(tum, tmp_path / "kitti"), "euroc": _write_euroc(tum, tmp_path / "data.csv"),
             "bag": write_ros1_bag(tum, tmp_path / "traj.bag"), "rosbag2": write_rosbag2(tum, tmp_path / "rosbag2")}
    assert (files["rosbag2"] / "metadata.yaml").is_file()
    for name, path in files.items():
        df, note = read_trajectory(path)
        assert len(df) == len(tum), name
        assert np.abs(df["stamp"].to_numpy() - tum["stamp"].to_numpy()).max() < 1e-6, name
        # as matrices: a quaternion from KITTI's rotation matrix may be -q
        assert np.abs(to_matrices(df[POSE_COLUMNS].to_numpy()) - to_matrices(tum[POSE_COLUMNS].to_numpy())).max() < 1e-9, name
        assert note.split()[0] in ("kitti", "euroc", "bag"), note
    dets = _detections(tmp_path)
    _import(dets, CAB / "truth_cam_poses.txt", tmp_path / "from-tum")
    for name in ("bag", "rosbag2"):
        _import(dets, files[name], tmp_path / f"from-{name}", "--trajectory-topic", "/camera_pose")
        a, b = pd.read_parquet(tmp_path / "from-tum" / "odometry.parquet"), pd.read_parquet(tmp_path / f"from-{name}" / "odometry.parquet")
        # a bag's stamps are whole nanoseconds: the poses are interpolated a fraction of a nanosecond apart
        assert np.abs(a[POSE_COLUMNS].to_numpy() - b[POSE_COLUMNS].to_numpy()).max() < 1e-6


def test_bad_input_is_one_line(tmp_path, cli_fails):
    """A missing column, a score above 1, a stamp the trajectory does not cover, a bag with two pose topics and no
    --trajectory-topic, a KITTI row count its times.txt does not match: one line, exit 1, nothing written."""
    tum = read_tum(CAB / "truth_cam_poses.txt")
    dets = _detections(tmp_path)
    table = pd.read_csv(dets)
    traj = CAB / "truth_cam_poses.txt"
    table.drop(columns=["score"]).to_csv(tmp_path / "noscore.csv", index=False)
    cli_fails(["import", tmp_path / "noscore.csv", traj, tmp_path / "o1"], "noscore.csv", "missing column(s) score")
    table.assign(score=[1.5] + [0.8] * (len(table) - 1)).to_csv(tmp_path / "score.csv", index=False)
    cli_fails(["import", tmp_path / "score.csv", traj, tmp_path / "o2"], "score.csv", "row 0, column score", "above 1")
    late = table.copy()
    late.loc[3, "stamp"] += 1000.0
    late.to_csv(tmp_path / "late.csv", index=False)
    cli_fails(["import", tmp_path / "late.csv", traj, tmp_path / "o3"], "late.csv", "row 3", "outside the trajectory")
    two = write_ros1_bag(tum, tmp_path / "two.bag", ("/a", "/b"))
    cli_fails(["import", dets, two, tmp_path / "o4"], "two.bag", "--trajectory-topic", "/a, /b")
    kitti = _write_kitti(tum, tmp_path / "kitti")
    np.savetxt(kitti.parent / "times.txt", tum["stamp"].to_numpy()[:-1])
    cli_fails(["import", dets, kitti, tmp_path / "o5"], "times.txt", "57 stamps for the 58 poses")
    cli_fails(["import", dets, traj, tmp_path / "o6", "--sensor-to-body", "0,0,0,0,0,0,2"], "imports.sensor_to_body",
              "unit quaternion")

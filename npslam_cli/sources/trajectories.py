"""Trajectories as users have them: TUM, KITTI, EuRoC files and pose topics of ROS 1 bags, rosbag2 folders and
MCAP files, read with evo's own readers (`evo.tools.file_interface`) into the project's pose table.

A KITTI poses file has no stamps: they come from a `times.txt` beside it (KITTI odometry's layout), else the row
number is the stamp (so a detection table can name its frame by number).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.errors import InputError

TRAJECTORY_FORMATS = ("tum", "kitti", "euroc", "bag")
POSE_MSG_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
                  "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry")


def is_bag(path: Path) -> bool:
    """A ROS 1 `.bag`, a rosbag2 folder (with `metadata.yaml`) or an MCAP file: what rosbags' AnyReader opens."""
    path = Path(path)
    return (path.is_file() and path.suffix.lower() in (".bag", ".mcap")) or (path / "metadata.yaml").is_file()


def trajectory_format(path: Path, fmt: str | None = None) -> str:
    """The format of a trajectory file: `fmt` when given, else a bag (see `is_bag`), EuRoC for `.csv`, KITTI
    when the first data row has 12 numbers, else TUM."""
    if fmt is not None:
        if fmt not in TRAJECTORY_FORMATS:
            raise InputError(path, f"unknown trajectory format {fmt!r} (known: {', '.join(TRAJECTORY_FORMATS)})")
        return fmt
    if is_bag(path):
        return "bag"
    if not Path(path).is_file():
        raise InputError(path, "trajectory file not found")
    if Path(path).suffix.lower() == ".csv":
        return "euroc"
    with open(path, "rb") as f:
        for raw in f:
            line = raw.decode("utf-8", "replace").strip()
            if line and not line.startswith("#"):
                return "kitti" if len(line.replace(",", " ").split()) == 12 else "tum"
    return "tum"


def _table(stamps: np.ndarray, xyz: np.ndarray, quat_wxyz: np.ndarray) -> pd.DataFrame:
    df = pd.DataFrame({"frame": np.arange(len(stamps), dtype=np.int64), "stamp": np.asarray(stamps, dtype=float)})
    df[["x", "y", "z"]] = np.asarray(xyz, dtype=float)
    df[["qx", "qy", "qz", "qw"]] = np.asarray(quat_wxyz, dtype=float)[:, [1, 2, 3, 0]]  # evo keeps w first
    return df


def _kitti_stamps(path: Path, n: int) -> tuple[np.ndarray, str]:
    times = Path(path).parent / "times.txt"
    if not times.is_file():
        return np.arange(n, dtype=float), "row number"
    try:
        t = np.loadtxt(times, dtype=float, ndmin=1)
    except ValueError as exc:
        raise InputError(times, f"not a KITTI times file (one stamp per line: {' '.join(str(exc).split())})") from exc
    if len(t) != n:
        raise InputError(times, f"{len(t)} stamps for the {n} poses of {Path(path).name}")
    return t, str(times)


def _open_bag(path: Path) -> Any:
    """The rosbags reader evo's `read_bag_trajectory` takes: rosbag1's for a `.bag`, rosbag2's otherwise (a folder,
    a `.db3` or `.mcap` file)."""
    if Path(path).suffix.lower() == ".bag":
        from rosbags.rosbag1 import Reader as Rosbag1Reader

        return Rosbag1Reader(Path(path))
    from rosbags.rosbag2 import Reader as Rosbag2Reader

    return Rosbag2Reader(Path(path))


def _read_bag(path: Path, topic: str | None) -> tuple[pd.DataFrame, str]:
    from evo.tools import file_interface

    try:
        with _open_bag(path) as reader:
            found = file_interface.get_supported_topics(reader)
            if topic is None:
                if len(found) != 1:
                    raise InputError(path, "name the trajectory's topic (--trajectory-topic): the pose topics are "
                                           f"{', '.join(found) or 'none'} ({', '.join(m.split('/')[-1] for m in POSE_MSG_TYPES)})")
                topic = found[0]
            traj = file_interface.read_bag_trajectory(reader, topic)
    except InputError:
        raise
    except file_interface.FileInterfaceException as exc:
        raise InputError(path, f"{' '.join(str(exc).split())}") from exc
    except Exception as exc:  # rosbags raises its own errors per format (ReaderError, ...), and OSError
        raise InputError(path, f"not a readable ROS bag ({type(exc).__name__}: {' '.join(str(exc).split())})") from exc
    return _table(traj.timestamps, traj.positions_xyz, traj.orientations_quat_wxyz), f"bag topic {topic}"


def read_trajectory(path: Path, fmt: str | None = None, topic: str | None = None) -> tuple[pd.DataFrame, str]:
    """A trajectory as pose rows (frame, stamp, x, y, z, qx, qy, qz, qw), checked (unit quaternions, within 0.01
    normalised; stamps increasing strictly), and a note of what was read (format, where KITTI's stamps came from)."""
    from evo.tools import file_interface

    from npslam_cli.io.checks import check_poses

    path = Path(path)
    kind = trajectory_format(path, fmt)
    try:
        if kind == "bag":
            df, note = _read_bag(path, topic)
        elif kind == "tum":
            from npslam_cli.io.artifacts import read_tum

            df, note = read_tum(path), "tum"
        elif kind == "euroc":
            traj = file_interface.read_euroc_csv_trajectory(str(path))
            df, note = _table(traj.timestamps, traj.positions_xyz, traj.orientations_quat_wxyz), "euroc"
        else:
            p = file_interface.read_kitti_poses_file(str(path))
            stamps, where = _kitti_stamps(path, p.num_poses)
            df, note = _table(stamps, p.positions_xyz, p.orientations_quat_wxyz), f"kitti (stamps: {where})"
    except file_interface.FileInterfaceException as exc:
        raise InputError(path, f"not a {kind.upper()} trajectory ({' '.join(str(exc).split())})") from exc
    except (ValueError, UnicodeDecodeError) as exc:  # evo's readers parse with numpy
        raise InputError(path, f"not a {kind.upper()} trajectory ({' '.join(str(exc).split())})") from exc
    if df.empty:
        raise InputError(path, "no poses")
    from npslam_cli.io.artifacts import validate_table

    df = validate_table(df, "poses", path)
    return check_poses(df, path, ""), note

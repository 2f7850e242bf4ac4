"""detect-ingest from a ROS 1 bag and a rosbag2 folder (rosbags' AnyReader): the cabinet keyframes written as a ROS 2
MCAP recording (helpers.write_cabinet_mcap), converted by rosbags into a rosbag2 folder (sqlite3) and a ROS 1 bag,
give the MCAP's measurements and odometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import SHARED_DATA, write_cabinet_mcap

from npslam_cli.config import IngestConfig
from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.io.artifacts import read_tum
from npslam_cli.sources.ingest.build import ingest

CAB = SHARED_DATA / "tum_fr3_cabinet_cubeslam"
pytestmark = pytest.mark.skipif(not CAB.is_dir(), reason="needs ../shared/data/tum_fr3_cabinet_cubeslam")


def _convert(mcap: Path, dst: Path, storage: str) -> Path:
    """rosbags' converter: the MCAP (opened as rosbag2) to a ROS 1 bag (`.bag` dst) or a rosbag2 folder."""
    from rosbags.convert import convert

    from npslam_cli.io.mcap import typestore

    convert([mcap], dst, dst_storage=storage, dst_version=8, compress=None, compress_mode="file",
            default_typestore=typestore(), typestore=None, exclude_topics=[], include_topics=[], exclude_msgtypes=[],
            include_msgtypes=[])
    return dst


def test_ros1_bag_and_rosbag2_folder_give_the_mcaps_log(tmp_path):
    """Four keyframes: the same measurements (boxes, centroids, points) and the recording's odometry, whichever
    container holds them."""
    gt = read_tum(CAB / "truth_cam_poses.txt")[["stamp", *POSE_COLUMNS]].to_numpy(dtype=float)
    mcap = write_cabinet_mcap(CAB, tmp_path / "rec.mcap", [(k, gt[k]) for k in range(10, 14)])
    bags = {"rosbag2": _convert(mcap, tmp_path / "rosbag2", "sqlite3"), "ros1": _convert(mcap, tmp_path / "rec.bag", "")}
    assert (bags["rosbag2"] / "metadata.yaml").is_file() and bags["ros1"].is_file()
    cfg = IngestConfig(workers=1)
    ref = ingest(mcap, cfg)
    cols = ["frame", "label", "score", "x", "y", "z", "n_points", "x1", "y1", "x2", "y2"]
    for name, bag in bags.items():
        got = ingest(bag, cfg)
        assert got.summary["odometry"] == "recording", name
        assert len(got.log.measurements) == len(ref.log.measurements) >= 4, name
        pd.testing.assert_frame_equal(got.log.measurements[cols], ref.log.measurements[cols], atol=1e-9)
        np.testing.assert_allclose(got.log.odometry[POSE_COLUMNS].to_numpy(), ref.log.odometry[POSE_COLUMNS].to_numpy(),
                                   atol=1e-12)

"""The report's trajectory errors as evo gives them: its result archives load with evo's own `load_res_file` and
hold the statistics metrics.json reports; evo's APE and RPE on the files the run wrote give the same numbers;
the rotational errors and evo's plots are there."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import copy_folders

from npslam_cli import pipeline
from npslam_cli.config import NpslamConfig
from npslam_cli.reporting.evo_results import PREFIX, STATISTICS


@pytest.fixture(scope="module")
def report(stage_dirs, tmp_path_factory) -> Path:
    """np-graph and ol on conftest's 120-pose log, and their report."""
    root = copy_folders(stage_dirs, tmp_path_factory.mktemp("evo"), "sim", "fbf")
    for m in ("np-graph", "ol"):
        pipeline.optimize_run(NpslamConfig.model_validate({"optimize": {"method": m}}), root / "fbf", root / m)
    pipeline.report(NpslamConfig(), [root / "np-graph", root / "ol"], root / "report")
    return root


def test_archives_load_in_evo_and_hold_the_reported_statistics(report):
    """Every method has ape/rpe x trans/rot archives; evo reads each (with its trajectories) and its stats are
    metrics.json's rmse, mean, median, std, min and max."""
    from evo.tools import file_interface

    metrics = json.loads((report / "report" / "metrics.json").read_text())["methods"]
    for method in ("np-graph", "ol"):
        for name, prefix in PREFIX.items():
            res = file_interface.load_res_file(report / "report" / "evo" / f"{method}_{name}.zip", load_trajectories=True)
            assert res.info["est_name"] == method
            for s in STATISTICS:
                assert metrics[method][f"{prefix}_{s}"] == pytest.approx(res.stats[s], rel=1e-12), (method, name, s)
            assert len(res.np_arrays["error_array"]) > 10
    assert metrics["ol"]["ate_rot_rmse"] > 0 and metrics["np-graph"]["rpe_rot_max"] >= metrics["np-graph"]["rpe_rot_rmse"]


def test_evo_on_the_written_files_gives_the_report(report):
    """evo's own pipeline on the files (the ground truth's trajectory.tum, the run's trajectory.tum), aligned with
    evo's Umeyama in SE(3) on this planar log's z = 0 poses, gives the report's translational and rotational ATE."""
    from evo import main_ape
    from evo.core import metrics, sync
    from evo.tools import file_interface

    reported = json.loads((report / "report" / "metrics.json").read_text())["methods"]["np-graph"]
    ref = file_interface.read_tum_trajectory_file(report / "sim" / "ground_truth" / "trajectory.tum")
    est = file_interface.read_tum_trajectory_file(report / "np-graph" / "trajectory.tum")
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.02)
    trans = main_ape.ape(ref, est, metrics.PoseRelation.translation_part, align=True)
    rot = main_ape.ape(ref, est, metrics.PoseRelation.rotation_angle_deg, align=True)
    assert trans.stats["rmse"] == pytest.approx(reported["ate_rmse"], abs=1e-6)
    assert rot.stats["rmse"] == pytest.approx(reported["ate_rot_rmse"], abs=1e-4)


def test_evo_plots_are_drawn(report):
    """traj_xyz, traj_rpy and an APE-coloured trajectory per method, as PNG images of some size."""
    import matplotlib.image as mpimg

    for name in ("traj_xyz.png", "traj_rpy.png", "ape_np-graph.png", "ape_ol.png"):
        img = mpimg.imread(report / "report" / "evo" / name)
        assert img.shape[0] > 300 and img.shape[1] > 300 and np.ptp(img) > 0.5, name

"""The paper's figures as a report draws them (`draw_figures`): every map aligned to the ground truth the
way its metrics were (`aligned`), the figures that apply to the runs, and why each other one is left out."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.io.artifacts import MapResult, MeasurementLog

FIGURES = {
    "ground_truth.png": "Figure 1: the ground-truth scene",
    "fbf_init.png": "Figure 2: the frame-by-frame initialization",
    "iterations.png": "Figure 3: np-graph after each iteration",
    "methods.png": "Figure 4: the methods on one scene",
    "errors.png": "Figure 5: errors per method",
    "iteration_curves.png": "Figure 6: objects, graph error and ATE per iteration",
    "association_frames.png": "Figure 7: frames of the recording, each box coloured by the object it was associated to",
}


# a sentence under a figure's caption, read with it
FIGURE_NOTES = {
    "iteration_curves.png": "The graph error is 0.5 Σ‖r‖² summed over the factors in the graph after the batch solve. "
                            "The graph error rises over the iterations because more measurements enter the graph: fewer "
                            "are outliers, so more measurement factors add their squared residuals to the sum; and as "
                            "objects merge, each object is a compromise between many detections instead of sitting "
                            "exactly on one (the FbF graph, one object per detection on the dead reckoning, fits every "
                            "factor exactly: error 0). A larger sum over more "
                            "factors is not divergence: the trajectory error (ATE, right) is what says whether the map "
                            "got better. Iterations without a batch solve (np-graph's tracklets, 1, and incremental "
                            "association, 2) have no point.",
}


def _ate_by_iteration(result: MapResult, log: MeasurementLog) -> list[float]:
    from npslam_cli.reporting.metrics import trajectory_errors

    assert result.iteration_poses is not None and log.gt_poses is not None
    return [float(trajectory_errors(poses, log.gt_poses, planar=log.planar)["ate_rmse"])
            for _, poses in result.iteration_poses.groupby("iteration")]


def _transform_poses(df: pd.DataFrame, T: np.ndarray) -> pd.DataFrame:
    from npslam_cli.core.geometry import POSE_COLUMNS, from_matrices, to_matrices

    out = df.copy()
    out[POSE_COLUMNS] = from_matrices(T[None] @ to_matrices(df[POSE_COLUMNS].to_numpy(dtype=float)))
    return out


def _transform_points(df: pd.DataFrame, T: np.ndarray) -> pd.DataFrame:
    out = df.copy()
    out[["x", "y", "z"]] = df[["x", "y", "z"]].to_numpy(dtype=float) @ T[:3, :3].T + T[:3, 3]
    return out


def aligned(result: MapResult, log: MeasurementLog, align: str = "always") -> tuple[MapResult, str]:
    """The result in the ground truth's frame (evo's alignment, as for the ATE; see metrics.alignment)."""
    from npslam_cli.reporting.metrics import alignment

    if log.gt_poses is None:
        return result, "none"
    kind, T = alignment(result.poses, log.gt_poses, align, log.planar)
    if T is None:
        return result, kind
    return dataclasses.replace(
        result, poses=_transform_poses(result.poses, T), objects=_transform_points(result.objects, T),
        iteration_objects=None if result.iteration_objects is None else _transform_points(result.iteration_objects, T),
        iteration_poses=None if result.iteration_poses is None else _transform_poses(result.iteration_poses, T)), kind


def fbf_map(results: dict[str, MapResult], fbf: MapResult | None = None) -> MapResult | None:
    """The frame-by-frame map Figure 2 shows: the fbf-init output given, else a run of it, else ol (the
    same map: dead reckoning, one object per detection). Never computed here: report runs no solver."""
    return fbf if fbf is not None else results.get("fbf") or results.get("ol")


def draw_figures(log: MeasurementLog, results: dict[str, MapResult], metrics: dict[str, dict[str, Any]],
                 folder: Path, align: str = "always", fbf: MapResult | None = None) -> tuple[list[str], dict[str, str]]:
    """Every figure the runs allow, into `folder`; the names drawn and, for the rest, why not (`fbf`: the
    fbf-init output the runs started from, see `fbf_map`)."""
    from npslam_cli.reporting import figures

    folder.mkdir(parents=True, exist_ok=True)
    drawn: list[str] = []
    skipped: dict[str, str] = {}
    init = fbf_map(results, fbf)
    results = {n: aligned(r, log, align)[0] for n, r in results.items()}
    if log.gt_poses is not None:
        figures.ground_truth_scene(log, folder / "ground_truth.png")
        drawn.append("ground_truth.png")
    else:
        skipped["ground_truth.png"] = "the log has no ground-truth poses"
    if init is not None:
        figures.fbf_scene(log, aligned(init, log, align)[0], folder / "fbf_init.png")
        drawn.append("fbf_init.png")
    else:
        skipped["fbf_init.png"] = "no fbf-init output: pass it among the runs (npslam report FBF RUN ...)"
    iterative = {n: r for n, r in results.items() if r.iterations is not None and len(r.iterations) > 2}
    if iterative:
        name = "np-graph" if "np-graph" in iterative else next(iter(iterative))
        figures.iteration_scenes(log, iterative[name], folder / "iterations.png")
        drawn.append("iterations.png")
    else:
        skipped["iterations.png"] = "no run iterates (np-graph does)"
    figures.methods_scenes(log, results, folder / "methods.png")
    drawn.append("methods.png")
    if figures.error_bars(metrics, folder / "errors.png") is not None:
        drawn.append("errors.png")
    else:
        skipped["errors.png"] = "no error metric is available"
    ate = {}
    if log.gt_poses is not None:
        ate = {n: _ate_by_iteration(r, log) for n, r in iterative.items() if r.iteration_poses is not None}
    if iterative:
        figures.iteration_curves(iterative, ate, folder / "iteration_curves.png")
        drawn.append("iteration_curves.png")
    else:
        skipped["iteration_curves.png"] = "no run iterates (np-graph does)"
    why = _association_frames(log, results, folder / "association_frames.png")
    if why is None:
        drawn.append("association_frames.png")
    else:
        skipped["association_frames.png"] = why
    return drawn, skipped


def _association_frames(log: MeasurementLog, results: dict[str, MapResult], path: Path) -> str | None:
    """Figure `association_frames.png` from the recording's own images; None when drawn, else why not."""
    from npslam_cli.config import IngestConfig
    from npslam_cli.errors import NpslamError
    from npslam_cli.reporting import figures
    from npslam_cli.sources.ingest import read_recording

    meas = log.measurements
    if not {"x1", "y1", "x2", "y2"} <= set(meas.columns):
        return "the measurements have no image boxes (a simulation)"
    source = log.dataset.get("source")
    if not source or not Path(source).is_dir():
        return "the log's recording folder (dataset.json source) is not there"
    name = "np-graph" if "np-graph" in results else next(iter(results))
    try:  # a detector placeholder: the frames are wanted, not a detection log
        rec = read_recording(Path(source), IngestConfig(detector="-"))
    except NpslamError as exc:
        return f"the recording does not read ({exc})"
    images = {}
    for k in figures.pick_frames(meas):
        rgb = rec.frames[k].load_rgb() if k < len(rec.frames) else None
        if rgb is not None:
            images[k] = rgb
    if not images:
        return "no frame image decodes"
    figures.association_frames(meas, results[name].associations, images, name, path)
    return None

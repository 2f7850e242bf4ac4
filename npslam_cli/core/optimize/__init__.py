"""Step 0-4 of the method (np-graph) and its baselines, one module per part:

- `problem`: the log as arrays (`prepare`) and step 3, the factor-graph solve (`solve`)
- `np_graph`: the method's main loop, in the method's steps
- `tracklets`, `closures`, `refine`: its association levels (detections to tracklets, tracklets
  to objects with jointly consistent loop closures, batch refinement) and `scores` (pure numpy)
- `associate`: the detection-level CRP sweep; `baselines`, `mu2016`: the methods compared
- `tables`: the result tables
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pandas as pd

from npslam_cli.config import Method, OptimizeConfig
from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.core.optimize.baselines import run_nn, run_ol, run_oracle, run_r_slam
from npslam_cli.core.optimize.mu2016 import run_mu2016
from npslam_cli.core.optimize.np_graph import run_np_graph
from npslam_cli.core.optimize.problem import Problem, Solution, prepare, solve
from npslam_cli.errors import MethodError
from npslam_cli.io.artifacts import MapResult, MeasurementLog
from npslam_cli.progress import Progress
from npslam_cli.timing import collect, part

__all__ = ["METHODS", "Problem", "Solution", "optimize", "prepare", "run_ol", "solve"]

# each method's function, by its name (the names and their order: config.Method, config.METHOD_NAMES)
METHODS: dict[Method, Callable[[Problem, np.ndarray, OptimizeConfig, Progress | None], MapResult]] = {
    "ol": run_ol,
    "r-slam": run_r_slam,
    "nn": run_nn,
    "mu2016": run_mu2016,
    "np-graph": run_np_graph,
    "oracle": run_oracle,
}


def optimize(log: MeasurementLog, init_poses: pd.DataFrame, cfg: OptimizeConfig,
             progress: Progress | None = None) -> MapResult:
    """Run one method on a log, starting from the initialization's poses (`result.timing`: wall
    seconds per part, see npslam_cli.timing)."""
    t0 = time.perf_counter()
    with collect():
        with part("prepare"):
            p = prepare(log, cfg)
        poses = init_poses.sort_values("frame")[POSE_COLUMNS].to_numpy(dtype=float)
        if len(poses) != len(p.odometry):
            raise MethodError("the initialization's poses do not match the log's frames")
        result = METHODS[cfg.method](p, poses, cfg, progress)
    if result.timing is not None:
        result.timing["seconds"] = round(time.perf_counter() - t0, 6)
    return result

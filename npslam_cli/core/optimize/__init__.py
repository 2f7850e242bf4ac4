"""Step 0-4 of the method (np-graph) and its baselines, one module per part:

- `problem`: the log as arrays (`prepare`) and step 3, the factor-graph solve (`solve`)
- `np_graph`: the method's main loop, in the method's steps
- `tracklets`, `closures`, `refine`: its association levels (detections to tracklets, tracklets
  to objects with jointly consistent loop closures, batch refinement) and `scores` (pure numpy)
- `associate`: the detection-level CRP sweep; `baselines`, `mu2016`: the methods compared
- `noise`, `components`, `looks`, `clock`: the noise estimated from the data (detection pairs, the solved graph's
  residuals, the error a pass shares, a clock offset between detections and poses)
- `tables`: the result tables
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import Method, OptimizeConfig
from npslam_cli.core.bearings import with_unplaced
from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.core.graph import HOLD_SIGMA, Held, collect_held
from npslam_cli.core.optimize.baselines import run_nn, run_ol, run_oracle, run_r_slam
from npslam_cli.core.optimize.mu2016 import run_mu2016
from npslam_cli.core.optimize.np_graph import run_np_graph
from npslam_cli.core.optimize.problem import Problem, Solution, prepare, solve
from npslam_cli.errors import MethodError, SolverWarning
from npslam_cli.io.artifacts import MapResult, MeasurementLog
from npslam_cli.progress import Progress
from npslam_cli.timing import collect, part

__all__ = ["METHODS", "Problem", "Solution", "optimize", "prepare", "run_ol", "solve", "with_placement"]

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
        with collect_held(remedies=well_posed(p)) as held:
            result = METHODS[cfg.method](p, poses, cfg, progress)
    if result.timing is not None:
        result.timing["seconds"] = round(time.perf_counter() - t0, 6)
    if held:
        result.notes = held_notes(p, result, held)
        for n in result.notes["held"]:
            warnings.warn(SolverWarning(n["message"]), stacklevel=2)
    return with_placement(p, result)


def with_placement(p: Problem, result: MapResult) -> MapResult:
    """A bearing log's map (core.bearings): its unplaced rays outliers of every association table, and what the
    placement did in the notes (solver_notes.json). A position log's map as it is."""
    if p.placement is None:
        return result
    result.associations = with_unplaced(result.associations, p.unplaced)
    if result.iteration_associations is not None:
        result.iteration_associations = with_unplaced(result.iteration_associations, p.unplaced)
    result.notes = {**(result.notes or {}), "bearing": p.placement}
    return result


WEAK_SIGMA = 1e3  # odometry sigmas above this hold no pose (pipeline.explain_solver_error says so)
SINGULAR_COND = 1e8  # a measurement covariance this badly conditioned, or with a variance below 1e-8 m², is near-singular


def well_posed(p: Problem) -> bool:
    """Every factor of the problem has a usable noise: odometry sigmas at most WEAK_SIGMA and no near-singular
    measurement covariance. Only then is a variable gtsam finds indeterminate one object's (or pose's) numerical
    trouble, held so that the run goes on; otherwise the input is broken as a whole and gtsam's error stands."""
    if max(p.sigma_xy, p.sigma_theta) > WEAK_SIGMA:
        return False
    if not len(p.cov):
        return True
    eig = np.linalg.eigvalsh(p.cov[:, : p.dim, : p.dim])
    return bool(eig[:, 0].min() >= 1e-8 and (eig[:, -1] / eig[:, 0]).max() <= SINGULAR_COND)


def held_notes(p: Problem, result: MapResult, held: list[Held]) -> dict[str, Any]:
    """What the run says of the variables its graphs held (`graph.Held`): one entry per hold (the variable, where
    gtsam found it indeterminate, the measurements and frames it covers, the object of the final map they
    belong to, -1 when they are outliers of it, and the warning's text) and the count per place."""
    frames = p.frames["frame"].to_numpy()
    final = pd.Series(result.associations["object"].to_numpy(), index=result.associations["det"].to_numpy())
    out: list[dict[str, Any]] = []
    for h in held:
        entry: dict[str, Any] = {"variable": f"{h.kind}{h.index}", "where": h.where}
        if h.kind == "x":
            entry["frame"] = int(frames[h.index])
            what = f"pose x{h.index} (log frame {entry['frame']})"
            fate = "nothing is held" if h.remedy == "QR" else "its estimate is the weak prior's and the odometry's"
        else:
            rows = h.rows if h.rows is not None else np.zeros(0, dtype=np.int64)
            dets = p.det[rows]
            objs = final.loc[dets].to_numpy() if len(dets) else np.zeros(0, dtype=np.int64)
            objs = objs[objs >= 0]
            entry["object"] = int(np.bincount(objs).argmax()) if len(objs) else -1
            entry["n_measurements"] = len(dets)
            seen = frames[p.frame_index[rows]] if len(rows) else np.zeros(0, dtype=np.int64)
            entry["frames"] = [int(seen.min()), int(seen.max())] if len(seen) else []
            span = f", frames {entry['frames'][0]}-{entry['frames'][1]}" if len(seen) else ""
            what = f"object l{h.index} of {result.method}'s association ({len(dets)} measurement(s){span})"
            fate = (f"it is object {entry['object']} of the map" if entry["object"] >= 0
                    else "its measurements are outliers of the map")
        entry["remedy"] = h.remedy
        if h.remedy == "QR":
            entry["message"] = (f"{result.method}: ISAM2's Cholesky factorization found the system indeterminate near {what} "
                                f"({h.where}; the long chain's information too poorly conditioned for it): refactored with QR "
                                f"and the run went on; {fate}")
        else:
            entry["message"] = (f"{result.method}: gtsam found {what} indeterminate ({h.where}): held with a weak prior "
                                f"({HOLD_SIGMA:g} m) and the run went on; {fate}")
        out.append(entry)
    counts: dict[str, int] = {}
    for e in out:
        key = f"{e['where']}, {e['remedy']}"
        counts[key] = counts.get(key, 0) + 1
    return {"held": out, "held_counts": counts}

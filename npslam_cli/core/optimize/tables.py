"""The result tables of every method: poses, objects, associations, per-iteration history."""

from __future__ import annotations

import numpy as np
import pandas as pd

from npslam_cli.core.class_model import class_posterior
from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.core.optimize.covariances import (
    chain_object_covariances,
    object_covariances,
    solved_object_covariances,
)
from npslam_cli.core.optimize.problem import GraphNoise, Problem
from npslam_cli.io.artifacts import COV_COLUMNS, MapResult
from npslam_cli.timing import current_parts, timed

# the marginal covariance of each object's position in the map frame (m^2), upper triangle: objects.parquet's
# columns (map.mcap draws the ellipses from them, `npslam export` carries them)
_COV_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@timed("tables")
def tables(p: Problem, poses: np.ndarray, assign: np.ndarray, locations: dict[int, np.ndarray],
            keep: dict[int, bool], alpha: np.ndarray, evidence: np.ndarray) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """poses / objects / associations tables; kept clusters renumbered 0..K-1."""
    pose_df = pd.DataFrame(poses, columns=POSE_COLUMNS)
    pose_df.insert(0, "stamp", p.frames["stamp"].to_numpy())
    pose_df.insert(0, "frame", p.frames["frame"].to_numpy())
    w, _ = p.world(poses)
    kept = [k for k in sorted(locations) if keep.get(k, True)]
    # per-object sums in one pass (the FbF iteration has one object per detection)
    row_of = np.full(int(max(assign.max(initial=-1), max(kept, default=-1))) + 2, -1, dtype=np.int64)
    row_of[kept] = np.arange(len(kept))
    r = np.where(assign >= 0, row_of[np.maximum(assign, 0)], -1)
    on = r >= 0
    K = len(kept)
    n_meas = np.bincount(r[on], minlength=K)
    counts = np.zeros((K, evidence.shape[1]))
    np.add.at(counts, r[on], evidence[on])
    s1 = np.zeros((K, w.shape[1]))
    np.add.at(s1, r[on], w[on])
    mean = s1 / np.maximum(n_meas, 1)[:, None]
    s2 = np.zeros((K, w.shape[1]))
    np.add.at(s2, r[on], (w[on] - mean[r[on]]) ** 2)  # centred: no cancellation on large coordinates
    spread = np.where(n_meas > 1, (s2 / np.maximum(n_meas, 1)[:, None]).mean(axis=1), 0.0)
    post = class_posterior(alpha, counts) if K else np.zeros((0, evidence.shape[1]))
    loc = np.zeros((K, 3))
    for n, k in enumerate(kept):
        loc[n, : len(locations[k])] = locations[k][:3]
    data: dict[str, object] = {"object": np.arange(K), "label": [p.classes[int(i)] for i in np.argmax(post[:, 1:], axis=1)] if K else [],
                               "x": loc[:, 0], "y": loc[:, 1], "z": loc[:, 2], "n_measurements": n_meas,
                               "p_false": post[:, 0], "var": spread}
    data.update({f"p_{c}": post[:, n + 1] for n, c in enumerate(p.classes)})
    rows = data
    cols = ["object", "label", "x", "y", "z", "n_measurements", "p_false", "var"] + [f"p_{c}" for c in p.classes]
    types = {c: "float64" for c in cols} | {"object": "int64", "n_measurements": "int64", "label": "object"}
    obj_df = pd.DataFrame(rows, columns=cols).astype(types)  # typed even when every object was pruned
    out = np.where(on, r, -1).astype(np.int64)
    assoc = pd.DataFrame({"det": p.det.astype(np.int64), "object": out})
    return pose_df, obj_df, assoc


def final_covariances(p: Problem, poses: np.ndarray, rows: np.ndarray, locations: np.ndarray,
                      noise: GraphNoise = GraphNoise()) -> np.ndarray:
    """(K, 3, 3) marginal covariance of each final object (z-terms 0 on planar logs): gtsam.Marginals of the
    factor graph of the final association at the final estimate, built with the noise of the method's solve
    (`noise`: r-slam's robust kernel, mu2016's published constants). That graph is the last solve's when the
    map is that solve's (its Marginals, which np-graph's merge step may already hold), else it is rebuilt
    (fbf-init and ol: dead reckoning, one object per detection; any object pruned or added after the last
    solve); both give the same (tested). Where gtsam finds that graph indeterminate, the odometry chain's
    (`chain_object_covariances`, an approximation)."""
    K, d = len(locations), p.dim
    try:
        cov = solved_object_covariances(p, poses, rows, K, noise)
        if cov is None:
            cov = object_covariances(p, poses, rows, locations, noise)
    except RuntimeError:  # gtsam cannot factor it (indeterminate: mu2016 collapses some objects onto a pose)
        cov = chain_object_covariances(p, poses, rows, K, noise)
    out = np.zeros((K, 3, 3))
    out[:, :d, :d] = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))  # gtsam's inverse is symmetric to rounding
    return out


def with_covariances(objects: pd.DataFrame, cov: np.ndarray) -> pd.DataFrame:
    """The objects table with the COV_COLUMNS of (K, 3, 3) covariances, after `var`."""
    out = objects.copy()
    at = list(out.columns).index("var") + 1
    for n, (name, (i, j)) in enumerate(zip(COV_COLUMNS, _COV_INDEX, strict=True)):
        out.insert(at + n, name, cov[:, i, j].astype("float64"))
    return out


def iteration_frames(it: int, assoc: pd.DataFrame, objs: pd.DataFrame,
                      poses: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """The association, objects and trajectory after iteration `it`, tagged with it."""
    out = []
    for df in (assoc, objs[["object", "label", "x", "y", "z"]], poses):
        d = df.copy()
        d.insert(0, "iteration", it)
        out.append(d)
    return out[0], out[1], out[2]


def finish(p: Problem, poses: np.ndarray, assign: np.ndarray, locations: dict[int, np.ndarray],
            keep: dict[int, bool], alpha: np.ndarray, evidence: np.ndarray, method: str,
            history: list[dict[str, float]], it_tables: list[tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]],
            noise: GraphNoise = GraphNoise()) -> MapResult:
    """The method's MapResult: the final tables, each object with its marginal covariance (`noise`: that of the
    method's solve, see final_covariances), the per-iteration history and the timing."""
    pose_df, obj_df, assoc = tables(p, poses, assign, locations, keep, alpha, evidence)
    obj_df = with_covariances(obj_df, final_covariances(p, poses, assoc["object"].to_numpy(),
                                                        obj_df[["x", "y", "z"]].to_numpy(dtype=float), noise))
    # wall times leave the tables (they would make reruns differ): to MapResult.timing / timing.json
    seconds = [float(row.pop("seconds", 0.0)) for row in history]
    iters = pd.DataFrame(history).astype({"iteration": "int64", "n_objects": "int64", "n_inliers": "int64",
                                          "n_changed": "int64"})
    a, o, t = (pd.concat([tabs[n] for tabs in it_tables], ignore_index=True) for n in range(3))
    timing = {"iteration_seconds": seconds, "parts": current_parts()}
    return MapResult(pose_df, obj_df, assoc, iters, a, o, method, t, timing)


def record(history: list[dict[str, float]], it: int, n_objects: int, n_inliers: int, err: float,
            seconds: float, n_changed: int) -> None:
    history.append({"iteration": it, "n_objects": n_objects, "n_inliers": n_inliers,
                    "graph_error": max(err, 0.0), "seconds": seconds, "n_changed": n_changed})


"""The result tables of every method: poses, objects, associations, per-iteration history."""

from __future__ import annotations

import numpy as np
import pandas as pd

from npslam_cli.artifacts import MapResult
from npslam_cli.class_model import class_posterior
from npslam_cli.geometry import POSE_COLUMNS
from npslam_cli.optimize.problem import Problem


def tables(p: Problem, poses: np.ndarray, assign: np.ndarray, locations: dict[int, np.ndarray],
            keep: dict[int, bool], alpha: np.ndarray, evidence: np.ndarray) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """poses / objects / associations tables; kept clusters renumbered 0..K-1."""
    pose_df = pd.DataFrame(poses, columns=POSE_COLUMNS)
    pose_df.insert(0, "stamp", p.frames["stamp"].to_numpy())
    pose_df.insert(0, "frame", p.frames["frame"].to_numpy())
    w, _ = p.world(poses)
    kept = [k for k in sorted(locations) if keep.get(k, True)]
    new_id = {k: n for n, k in enumerate(kept)}
    rows = []
    for k in kept:
        members = assign == k
        post = class_posterior(alpha, evidence[members].sum(axis=0))[0]
        loc = np.zeros(3)
        loc[: len(locations[k])] = locations[k][: 3]
        spread = float(np.var(w[members], axis=0).mean()) if members.sum() > 1 else 0.0
        row = {"object": new_id[k], "label": p.classes[int(np.argmax(post[1:]))], "x": loc[0], "y": loc[1],
               "z": loc[2], "n_measurements": int(members.sum()), "p_false": float(post[0]), "var": spread}
        row.update({f"p_{c}": float(post[n + 1]) for n, c in enumerate(p.classes)})
        rows.append(row)
    cols = ["object", "label", "x", "y", "z", "n_measurements", "p_false", "var"] + [f"p_{c}" for c in p.classes]
    types = {c: "float64" for c in cols} | {"object": "int64", "n_measurements": "int64", "label": "object"}
    obj_df = pd.DataFrame(rows, columns=cols).astype(types)  # typed even when every object was pruned
    out = np.array([new_id.get(int(k), -1) if k >= 0 else -1 for k in assign], dtype=np.int64)
    assoc = pd.DataFrame({"det": p.det.astype(np.int64), "object": out})
    return pose_df, obj_df, assoc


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
            history: list[dict[str, float]], it_tables: list[tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]]) -> MapResult:
    pose_df, obj_df, assoc = tables(p, poses, assign, locations, keep, alpha, evidence)
    iters = pd.DataFrame(history).astype({"iteration": "int64", "n_objects": "int64", "n_inliers": "int64",
                                          "n_changed": "int64"})
    a, o, t = (pd.concat([tabs[n] for tabs in it_tables], ignore_index=True) for n in range(3))
    return MapResult(pose_df, obj_df, assoc, iters, a, o, method, t)


def record(history: list[dict[str, float]], it: int, n_objects: int, n_inliers: int, err: float,
            seconds: float, n_changed: int) -> None:
    history.append({"iteration": it, "n_objects": n_objects, "n_inliers": n_inliers,
                    "graph_error": max(err, 0.0), "seconds": seconds, "n_changed": n_changed})


"""Objects from boxes alone: a bearing measurement (the ray through a box's centre) placed by triangulation.

A bearing row of a measurement log (`kind` = "bearing") holds the unit ray in the sensor frame (x y z) and its
angular noise (`bearing_sigma`, rad). A single ray says nothing about how far the object is, so before any method
sees the log its rays are placed (`place_bearings`), in three steps named as in docs/method.md ("Bearings"):

1. track_rays       rays to tracks, one pass in time order under the odometry's poses: each frame's rays are matched
                    (Hungarian, one ray per track per frame, same class) to the tracks seen in the last `gap` frames
                    by the angle between the ray and the track's prediction (its triangulated point once it has one,
                    else its last ray, with an allowance for the translation since: parallax of an object at `near`)
2. triangulate      each track's point: the rays' weighted least squares (each ray weighted by its angular noise
                    times its depth, iterated), its covariance (the inverse of the rays' information, plus the
                    odometry's drift over the track), and the tests that it is well conditioned: enough rays, the
                    parallax between them, the depth's uncertainty against the depth, every depth in front of the
                    camera, the rays consistent with one point (chi-square)
3. lift             every ray of a placed track becomes a position measurement at its depth to the track's point:
                    across the ray the angular noise times the depth, along it the triangulated depth's variance
                    times the track's size n (so the track's n rays together carry that depth once, in the
                    association's track means and in the graph's factors alike)

A ray whose track is not well conditioned is not placed: it leaves the log (its detection is an outlier of every
map, counted per reason). What this approximates: a graph factor of a placed ray is a bearing with a weak range
(`BearingRangeFactor`, range noise sqrt(n) times the triangulated depth's), not a pure bearing factor; the range
comes from the same rays under the odometry's relative poses over the track, where drift is smallest.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.core.assignment import min_cost_assignment
from npslam_cli.core.geometry import POSE_COLUMNS, to_matrices
from npslam_cli.core.size_prior import range_prior
from npslam_cli.errors import InputError
from npslam_cli.io.records import MeasurementLog
from npslam_cli.settings import BearingConfig

REASONS = ("too few rays", "too little parallax", "depth too uncertain", "behind the camera", "rays inconsistent")
_NO = 1e9


def is_bearing_log(log: MeasurementLog) -> bool:
    """The log's measurements are bearings (dataset.json `measurement`, or a `kind` column saying so)."""
    if log.dataset.get("measurement") == "bearing":
        return True
    m = log.measurements
    return "kind" in m.columns and bool((m["kind"] == "bearing").any())


@dataclass
class Placement:
    """A bearing log placed: the position log every method solves, and what was left out and why."""

    log: MeasurementLog  # its `cov`: each placed ray's own noise and the error its track shares (own + shared)
    unplaced: pd.DataFrame  # det, reason
    summary: dict[str, Any] = field(default_factory=dict)
    shared: np.ndarray | None = None  # (placed, 3, 3) sensor frame: the track's depth error, along the ray
    track_size: np.ndarray | None = None  # (placed,) the rays of each ray's track


@dataclass
class _Track:
    rays: list[int]
    last: int
    A: np.ndarray
    b: np.ndarray


def _rays(log: MeasurementLog) -> tuple[pd.DataFrame, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                        np.ndarray]:
    """The measurements sorted by det, their frames' rows, the rays' origins and unit directions in the world
    (under the odometry), their angular sigmas, the frames' rotations and the unit rays in the sensor frame (planar:
    in the plane)."""
    m = log.measurements.sort_values("det").reset_index(drop=True)
    odom = log.odometry
    row_of = pd.Series(np.arange(len(odom)), index=odom["frame"].to_numpy())
    rows = row_of.loc[m["frame"].to_numpy()].to_numpy()
    T = to_matrices(odom[POSE_COLUMNS].to_numpy(dtype=float))[rows]
    u = m[["x", "y", "z"]].to_numpy(dtype=float).copy()
    if log.planar:
        u[:, 2] = 0.0
    norm = np.linalg.norm(u, axis=1)
    bad = np.flatnonzero(~(norm > 1e-9))
    if len(bad):
        raise InputError(log.source or "measurements", f"row {int(bad[0])} (det {int(m['det'][bad[0]])}): a bearing "
                         "needs a non-zero ray x, y, z")
    if "bearing_sigma" not in m.columns:
        raise InputError(log.source or "measurements", "a bearing log needs the column bearing_sigma (rad)")
    sig = m["bearing_sigma"].to_numpy(dtype=float)
    bad = np.flatnonzero(~(sig > 0))
    if len(bad):
        raise InputError(log.source or "measurements", f"row {int(bad[0])} (det {int(m['det'][bad[0]])}): "
                         "bearing_sigma must be a positive number (rad)")
    u /= norm[:, None]
    d = np.einsum("nij,nj->ni", T[:, :3, :3], u)  # planar: a turn about z keeps z = 0
    return m, rows, T[:, :3, 3].copy(), d, sig, T[:, :3, :3].copy(), u


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.asarray(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def track_rays(labels: np.ndarray, rows: np.ndarray, o: np.ndarray, d: np.ndarray, sig: np.ndarray,
               cfg: BearingConfig) -> np.ndarray:
    """Step 1: the track of every ray (module docstring)."""
    n = len(labels)
    of = np.full(n, -1, dtype=np.int64)
    tracks: list[_Track] = []
    active: list[int] = []
    order = np.argsort(rows, kind="stable")
    bounds = np.flatnonzero(np.diff(rows[order])) + 1
    eye = np.eye(3)
    for idx in np.split(order, bounds) if n else []:
        f = int(rows[idx[0]])
        active = [k for k in active if tracks[k].last >= f - cfg.gap]
        cost = np.full((len(idx), len(active)), _NO)
        for c, k in enumerate(active):
            tr = tracks[k]
            same = labels[idx] == labels[tr.rays[0]]
            if not same.any():
                continue
            pred, allow = _predict(tr, o[idx[0]], d, o, sig, cfg)
            ang = _angle(d[idx], pred[None])
            gate = cfg.gate_sigma * sig[idx] + allow
            ok = same & (ang <= gate)
            cost[ok, c] = ang[ok] / gate[ok]
        rows_, cols = min_cost_assignment(cost) if len(active) else (np.zeros(0, int), np.zeros(0, int))
        taken = {int(r): int(c) for r, c in zip(rows_, cols, strict=True) if cost[r, c] < _NO / 2}
        for a, i in enumerate(idx):
            P = (eye - np.outer(d[i], d[i])) / sig[i] ** 2
            if a in taken:
                k = active[taken[a]]
                tr = tracks[k]
                tr.rays.append(int(i))
                tr.last, tr.A, tr.b = f, tr.A + P, tr.b + P @ o[i]
            else:
                k = len(tracks)
                tracks.append(_Track([int(i)], f, P, P @ o[i]))
                active.append(k)
            of[i] = k
    return of


def _predict(tr: _Track, origin: np.ndarray, d: np.ndarray, o: np.ndarray, sig: np.ndarray,
             cfg: BearingConfig) -> tuple[np.ndarray, float]:
    """Where a track's next ray from `origin` should point, and the allowance on the angle beyond the ray's noise:
    towards the track's point (its rays' least squares) when that is better determined than the last ray moved by
    the parallax of an object at `near`."""
    last = tr.rays[-1]
    pred, allow = d[last], float(np.linalg.norm(origin - o[last])) / cfg.near
    if len(tr.rays) >= 2:
        w = np.linalg.eigvalsh(tr.A)
        if w[0] > 0:
            ray = np.linalg.solve(tr.A, tr.b) - origin
            depth = float(np.linalg.norm(ray))
            spread = cfg.gate_sigma / float(np.sqrt(w[0]))  # the angular weights' depth spread, seen as an angle
            if depth > cfg.near and spread < allow:
                return ray / depth, spread
    return pred, allow


def triangulate(o: np.ndarray, d: np.ndarray, sig: np.ndarray, planar: bool, near: float, steps: np.ndarray,
                odom: tuple[float, float], prior: tuple[np.ndarray, np.ndarray] | None = None, iterations: int = 3
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step 2's point: the weighted least-squares intersection of rays (origins o, unit directions d, angular sigmas
    `sig`, each weighted by its sigma times its depth), its covariance, each ray's depth to it and each ray's sigma
    across it at that depth with the drift (for the rays' consistency test).

    `steps` are the rays' signed odometry steps from the track's middle pose, the reference. The covariance is the
    rays' own noise (the inverse information A^-1) and the odometry's drift between the rays, a random walk:
    a step error (translation sigma_xy, rotation sigma_theta per axis) moves every ray beyond it on its side, and
    the point by A^-1 S (dt + dphi x (X - o_k)), S the weights of the rays beyond the step. Summed over the steps
    (`_drift_covariance`), A^-1 (sum S Q S^T) A^-1 joins A^-1. `prior`: each ray's range prior and its sigma
    (core.size_prior), information along the ray."""
    dim = 2 if planar else 3
    oo, dd = o[:, :dim], d[:, :dim]
    proj = np.eye(dim)[None] - dd[:, :, None] * dd[:, None, :]
    s = sig.copy()
    X = np.zeros(dim)
    Wr = np.zeros_like(proj) if prior is None else dd[:, :, None] * dd[:, None, :] / (prior[1] ** 2)[:, None, None]
    at = oo if prior is None else oo + prior[0][:, None] * dd  # where each ray's prior puts the point
    for _ in range(iterations):
        W = proj / (s**2)[:, None, None]
        X = np.linalg.solve((W + Wr).sum(axis=0) + np.eye(dim) * 1e-12,
                            np.einsum("nij,nj->i", W, oo) + np.einsum("nij,nj->i", Wr, at))
        s = sig * np.maximum(np.einsum("ni,ni->n", dd, X[None] - oo), near)
    W = proj / (s**2)[:, None, None]
    Ainv = np.linalg.inv((W + Wr).sum(axis=0) + np.eye(dim) * 1e-12)
    P = Ainv + Ainv @ _drift_covariance(W, oo, X, steps, odom) @ Ainv
    depth = np.einsum("ni,ni->n", dd, X[None] - oo)
    reach = np.linalg.norm(X[None] - oo, axis=1)
    across = np.sqrt((sig * np.maximum(depth, near)) ** 2 + np.abs(steps) * (odom[0] ** 2 + (odom[1] * reach) ** 2))
    return X, P, depth, across


def _drift_covariance(W: np.ndarray, o: np.ndarray, X: np.ndarray, steps: np.ndarray, odom: tuple[float, float]
                      ) -> np.ndarray:
    """sum over the odometry steps between the rays of S_k Q S_k^T (`triangulate`), on each side of the middle."""
    dim = W.shape[1]
    out = np.zeros((dim, dim))
    for side in (steps < 0, steps > 0):
        idx = np.flatnonzero(side)
        if not len(idx):
            continue
        idx = idx[np.argsort(np.abs(steps[idx]), kind="stable")]
        a = np.abs(steps[idx])
        S = np.cumsum(W[idx][::-1], axis=0)[::-1]  # S[j]: the rays from j on (those at least a[j] steps out)
        gaps = np.diff(np.concatenate([[0.0], a]))
        r = X[None] - o[idx]
        if dim == 2:  # a turn about the vertical moves the point across r
            rr = np.stack([-r[:, 1], r[:, 0]], axis=1)
            R = rr[:, :, None] * rr[:, None, :]
        else:  # |r|^2 I - r r^T = [r]x [r]x^T
            R = np.einsum("n,ij->nij", np.einsum("ni,ni->n", r, r), np.eye(3)) - r[:, :, None] * r[:, None, :]
        Q = odom[0] ** 2 * np.eye(dim)[None] + odom[1] ** 2 * R
        out += np.einsum("n,nij,njk,nlk->il", gaps, S, Q, S)
    return out


def place_bearings(log: MeasurementLog, cfg: BearingConfig) -> Placement:
    """Steps 1-3 (module docstring): the position log of a bearing log's placed rays."""
    m, rows, o, d, sig, R, u_sensor = _rays(log)
    planar = log.planar
    labels = m["label"].to_numpy()
    of = track_rays(labels, rows, o, d, sig, cfg)
    noise = log.dataset.get("noise", {})
    s_xy, s_th = float(noise.get("odom_sigma_xy", 0.02)), float(noise.get("odom_sigma_theta", 0.02))
    offset = np.zeros((len(m), 3))
    cov = np.zeros((len(m), 3, 3))
    shared = np.zeros((len(m), 3, 3))
    size = np.zeros(len(m))
    reason = np.full(len(m), "", dtype=object)
    extent = _extent(m, log.dataset.get("camera"))
    placed_tracks = 0
    order = np.argsort(of, kind="stable")
    todo = list(np.split(order, np.flatnonzero(np.diff(of[order])) + 1)) if len(m) else []
    while todo:
        idx = todo.pop()
        why = _place_track(idx, o, d, sig, rows, planar, cfg, (s_xy, s_th), (u_sensor, extent, R, labels),
                           (offset, cov, shared, size))
        if why == "rays inconsistent" and len(idx) >= 2 * cfg.min_rays:  # two objects, or a view that wandered:
            half = len(idx) // 2  # each half placed on its own (idx is in time order)
            todo += [idx[:half], idx[half:]]
            continue
        reason[idx] = why
        placed_tracks += why == ""
    ok = reason == ""
    placed = m.loc[ok].copy()
    placed["x"], placed["y"], placed["z"] = offset[ok, 0], offset[ok, 1], offset[ok, 2]
    if planar:
        cov[:, 2, 2] = 1.0
    placed["cov"] = [c.reshape(-1).tolist() for c in (cov + shared)[ok]]
    placed = placed.drop(columns=[c for c in ("kind", "bearing_sigma") if c in placed.columns])
    dataset = {k: v for k, v in log.dataset.items() if k != "measurement"}
    dataset["placed_from"] = "bearing"
    out = MeasurementLog(placed.reset_index(drop=True), log.odometry, dataset, log.gt_poses, log.gt_objects, log.source)
    unplaced = pd.DataFrame({"det": m["det"].to_numpy()[~ok], "reason": reason[~ok].astype(str)})
    counts = {r: int((reason == r).sum()) for r in REASONS if (reason == r).any()}
    summary = {"rays": len(m), "tracks": int(of.max()) + 1 if len(m) else 0, "placed_tracks": int(placed_tracks),
               "placed_rays": int(ok.sum()), "unplaced": counts}
    return Placement(out, unplaced, summary, shared[ok], size[ok])


def _place_track(idx: np.ndarray, o: np.ndarray, d: np.ndarray, sig: np.ndarray, rows: np.ndarray, planar: bool,
                 cfg: BearingConfig, odom: tuple[float, float], rays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                 out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> str:
    """Steps 2 and 3 for one track: "" when placed (its rows of `out`, the offsets, own and shared covariances and
    track sizes, filled), else the reason."""
    n = len(idx)
    if n < cfg.min_rays:
        return "too few rays"
    dim = 2 if planar else 3
    dd = d[idx, :dim]
    mean = dd.mean(axis=0)
    mean /= max(float(np.linalg.norm(mean)), 1e-12)
    parallax = 2.0 * float(_angle(dd, mean[None]).max())
    if parallax < np.radians(cfg.min_parallax_deg):
        return "too little parallax"
    steps = (rows[idx] - np.median(rows[idx])).astype(float)
    u_sensor, extent, R, labels = rays
    prior = range_prior(labels[idx], extent[idx], n, cfg.size_prior_sigma) if cfg.size_prior else None
    X, P, depth, across = triangulate(o[idx], d[idx], sig[idx], planar, cfg.near, steps, odom, prior)
    if depth.min() < cfg.near * 0.5:
        return "behind the camera"
    # the rays' residuals against the point, in their sigmas across: (dim - 1) per ray, less the point's dim
    ray = X[None] - o[idx, :dim]
    ang = _angle(ray / np.linalg.norm(ray, axis=1)[:, None], dd)
    if float(np.sum((ang * depth / across) ** 2)) > _chi2_ppf(cfg.consistency, max(n * (dim - 1) - dim, 1)):
        return "rays inconsistent"
    along = np.einsum("ni,ij,nj->n", dd, P, dd)
    if float(np.sqrt(along.max())) > cfg.max_depth_ratio * float(np.median(depth)):
        return "depth too uncertain"
    u = u_sensor[idx]
    perp = (sig[idx] * depth) ** 2
    eye = np.eye(3)
    if planar:
        eye = np.diag([1.0, 1.0, 0.0])
    offset, cov, shared, size = out
    offset[idx] = u * depth[:, None]
    cov[idx] = perp[:, None, None] * eye[None]
    view = cfg.view_sigma * float(np.median(extent[idx] * depth))  # the box centre is not the object's centre
    # the track's point error in each ray's sensor frame (its depth, and the drift over the track across it)
    P3 = np.zeros((3, 3))
    P3[:dim, :dim] = P
    Ri = R[idx]
    shared[idx] = np.transpose(Ri, (0, 2, 1)) @ P3 @ Ri + view**2 * eye[None]
    size[idx] = n
    return ""


def _extent(m: pd.DataFrame, camera: dict[str, float] | None) -> np.ndarray:
    """Each ray's box diagonal as an angle (rad; 0 without boxes or a camera)."""
    if camera is None or not {"x1", "y1", "x2", "y2"} <= set(m.columns):
        return np.zeros(len(m))
    diag = np.hypot(m["x2"].to_numpy(dtype=float) - m["x1"].to_numpy(dtype=float),
                    m["y2"].to_numpy(dtype=float) - m["y1"].to_numpy(dtype=float))
    return np.asarray(np.nan_to_num(diag) / np.sqrt(float(camera["fx"]) * float(camera["fy"])))


def _chi2_ppf(p: float, dof: int) -> float:
    from npslam_cli.core.optimize.scores import chi2

    return float(chi2.ppf(p, dof))


def with_unplaced(assoc: pd.DataFrame, unplaced: pd.DataFrame | None) -> pd.DataFrame:
    """An association table (or a per-iteration one) with a bearing log's unplaced rays as outliers (object -1)."""
    if unplaced is None or not len(unplaced):
        return assoc
    if "iteration" in assoc.columns:
        its = assoc["iteration"].unique()
        left = pd.DataFrame({"iteration": np.repeat(its, len(unplaced)).astype(assoc["iteration"].dtype),
                             "det": np.tile(unplaced["det"].to_numpy(dtype=np.int64), len(its)), "object": -1})
        keys = ["iteration", "det"]
    else:
        left = pd.DataFrame({"det": unplaced["det"].to_numpy(dtype=np.int64), "object": -1})
        keys = ["det"]
    out = pd.concat([assoc, left.astype({"object": assoc["object"].dtype})], ignore_index=True)
    return out.sort_values(keys, kind="stable").reset_index(drop=True)

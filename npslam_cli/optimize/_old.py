"""The alternating optimization of the nonparametric pose graph and the paper's baselines.

np-graph: 1 associate (DP/CRP) -> 2 class posterior (Dirichlet) -> 3 solve (gtsam LM, marginals)
-> 4 prune false positives (label-0 posterior), repeated until the association stops changing.
Baselines: ol (the FbF result), r-slam (one robust landmark per class), nn (greedy nearest
neighbour with chi-square gating), oracle (the true association).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.special import gammaln
from scipy.stats import chi2

from npslam_cli.artifacts import MapResult, MeasurementLog, cov_matrices
from npslam_cli.optimize.associate import AssociationInput, associate, same_partition
from npslam_cli.class_model import class_posterior, dirichlet_prior, label_evidence
from npslam_cli.config import OptimizeConfig
from npslam_cli.errors import MethodError
from npslam_cli.geometry import POSE_COLUMNS, rotate_covariances, sensor_to_world, to_matrices
from npslam_cli.graph import PoseGraph

Progress = Callable[[str, int, int], None]

DEFAULT_ODOM_SIGMA_XY = 0.05
DEFAULT_ODOM_SIGMA_THETA = 0.02
DEFAULT_MEAS_SIGMA = 0.1


@dataclass
class Problem:
    """A measurement log prepared for the solver: arrays indexed by measurement and by frame."""

    planar: bool
    classes: list[str]
    det: np.ndarray
    frame_index: np.ndarray  # row of the pose table for each measurement
    label: np.ndarray  # 1..C
    score: np.ndarray
    offset: np.ndarray  # (N, 3) sensor frame
    cov: np.ndarray  # (N, 3, 3) sensor frame
    odometry: np.ndarray  # (T, 7) odometry poses, for the between-factors
    frames: pd.DataFrame  # frame, stamp
    sigma_xy: float
    sigma_theta: float
    prior_sigma: float
    gt_object: np.ndarray | None

    @property
    def dim(self) -> int:
        return 2 if self.planar else 3

    def world(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points and world covariances of every measurement under `poses`."""
        T = to_matrices(poses)[self.frame_index]
        w = sensor_to_world(T, self.offset)
        c = rotate_covariances(T, self.cov)
        d = self.dim
        return w[:, :d], c[:, :d, :d]


def prepare(log: MeasurementLog, cfg: OptimizeConfig) -> Problem:
    """Arrays for the solver from a measurement log (sigmas: config, then dataset.json, then defaults)."""
    noise = log.dataset.get("noise", {})
    sigma_xy = cfg.noise.odom_sigma_xy or noise.get("odom_sigma_xy") or DEFAULT_ODOM_SIGMA_XY
    sigma_th = cfg.noise.odom_sigma_theta or noise.get("odom_sigma_theta") or DEFAULT_ODOM_SIGMA_THETA
    meas_sigma = cfg.noise.meas_sigma or noise.get("meas_sigma") or DEFAULT_MEAS_SIGMA
    m = log.measurements.sort_values("det").reset_index(drop=True)
    odom = log.odometry
    row_of = pd.Series(np.arange(len(odom)), index=odom["frame"].to_numpy())
    classes = list(log.dataset["classes"])
    lab = {c: n + 1 for n, c in enumerate(classes)}
    cov = cov_matrices(m, float(meas_sigma), log.planar)
    if log.planar:
        cov[:, 2, 2] = 1.0  # unused third axis; keeps the matrices invertible
    gt = m["gt_object"].to_numpy() if "gt_object" in m.columns else None
    return Problem(
        planar=log.planar, classes=classes, det=m["det"].to_numpy(),
        frame_index=row_of.loc[m["frame"].to_numpy()].to_numpy(),
        label=m["label"].map(lab).to_numpy().astype(np.int64), score=m["score"].to_numpy(dtype=float),
        offset=m[["x", "y", "z"]].to_numpy(dtype=float), cov=cov,
        odometry=odom[POSE_COLUMNS].to_numpy(dtype=float), frames=odom[["frame", "stamp"]].copy(),
        sigma_xy=float(sigma_xy), sigma_theta=float(sigma_th), prior_sigma=cfg.noise.prior_sigma, gt_object=gt,
    )


# -- step 3: solve -----------------------------------------------------------------------------
def solve(p: Problem, poses: np.ndarray, assign: np.ndarray, cfg: OptimizeConfig,
          robust: str | None = None, robust_k: float | None = None) -> tuple[np.ndarray, dict[int, np.ndarray], float, PoseGraph]:
    """Poses and object locations given the association (assign = -1 leaves a measurement out)."""
    g = PoseGraph(p.planar)
    for t, row in enumerate(poses):
        g.add_pose(t, row)
    g.add_prior(0, p.odometry[0], p.prior_sigma)
    for t in range(1, len(poses)):
        g.add_odometry(t - 1, t, p.odometry[t - 1], p.odometry[t], p.sigma_xy, p.sigma_theta)
    w, _ = p.world(poses)
    ids = np.unique(assign[assign >= 0])
    for k in ids:
        loc = np.zeros(3)
        loc[: p.dim] = np.median(w[assign == k], axis=0) if robust else w[assign == k].mean(axis=0)
        g.add_object(int(k), loc)
    for i in np.flatnonzero(assign >= 0):
        g.add_measurement(int(p.frame_index[i]), int(assign[i]), p.offset[i], p.cov[i], robust,
                          cfg.robust_k if robust_k is None else robust_k)
    err = g.optimize(cfg.lm_max_iterations)
    objs = g.objects()
    return g.poses(), {int(k): objs[n] for n, k in enumerate(g.object_ids)}, err, g


def _pose_jacobians(p: Problem, poses: np.ndarray) -> np.ndarray:
    """d(world point)/d(pose tangent) for every measurement, in gtsam's tangent order."""
    T = to_matrices(poses)[p.frame_index]
    R = T[:, :3, :3]
    o = p.offset
    if p.planar:
        J = np.zeros((len(o), 2, 3))
        J[:, :, :2] = R[:, :2, :2]
        J[:, :, 2] = np.einsum("nij,nj->ni", R[:, :2, :2], np.column_stack([-o[:, 1], o[:, 0]]))
        return J
    skew = np.zeros((len(o), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -o[:, 2], o[:, 1], -o[:, 0]
    skew -= np.transpose(skew, (0, 2, 1))
    return np.concatenate([-R @ skew, R], axis=2)


def _base_log_density(w: np.ndarray, margin: float) -> float:
    """log p0: uniform over the mapped area (or volume), with a margin."""
    ext = w.max(axis=0) - w.min(axis=0) + 2.0 * margin
    return float(-np.sum(np.log(np.maximum(ext, 1e-3))))


# -- the outputs ----------------------------------------------------------------------------------
def _tables(p: Problem, poses: np.ndarray, assign: np.ndarray, locations: dict[int, np.ndarray],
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


def _iteration_frames(it: int, assoc: pd.DataFrame, objs: pd.DataFrame,
                      poses: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """The association, objects and trajectory after iteration `it`, tagged with it."""
    out = []
    for df in (assoc, objs[["object", "label", "x", "y", "z"]], poses):
        d = df.copy()
        d.insert(0, "iteration", it)
        out.append(d)
    return out[0], out[1], out[2]


def _finish(p: Problem, poses: np.ndarray, assign: np.ndarray, locations: dict[int, np.ndarray],
            keep: dict[int, bool], alpha: np.ndarray, evidence: np.ndarray, method: str,
            history: list[dict[str, float]], it_tables: list[tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]]) -> MapResult:
    pose_df, obj_df, assoc = _tables(p, poses, assign, locations, keep, alpha, evidence)
    iters = pd.DataFrame(history).astype({"iteration": "int64", "n_objects": "int64", "n_inliers": "int64",
                                          "n_changed": "int64"})
    a, o, t = (pd.concat([tables[n] for tables in it_tables], ignore_index=True) for n in range(3))
    return MapResult(pose_df, obj_df, assoc, iters, a, o, method, t)


def _record(history: list[dict[str, float]], it: int, n_objects: int, n_inliers: int, err: float,
            seconds: float, n_changed: int) -> None:
    history.append({"iteration": it, "n_objects": n_objects, "n_inliers": n_inliers,
                    "graph_error": max(err, 0.0), "seconds": seconds, "n_changed": n_changed})


# -- the methods ---------------------------------------------------------------------------------------
def fbf_objects(p: Problem, poses: np.ndarray) -> dict[int, np.ndarray]:
    """Frame-by-frame: every measurement is its own object at x_t * o_i."""
    w, _ = p.world(poses)
    return {i: w[i] for i in range(len(w))}


def run_ol(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """Open loop: dead reckoning and one object per detection (the FbF result)."""
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    assign = np.arange(len(p.det), dtype=np.int64)
    locs = fbf_objects(p, poses)
    pose_df, obj_df, assoc = _tables(p, poses, assign, locs, {}, alpha, ev)
    history: list[dict[str, float]] = []
    _record(history, 0, len(obj_df), len(assign), 0.0, 0.0, 0)
    return _finish(p, poses, assign, locs, {}, alpha, ev, "ol", history, [_iteration_frames(0, assoc, obj_df, pose_df)])


def run_np_graph(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """The nonparametric pose graph: associate, class posterior, solve, prune; until stable."""
    n_cls = len(p.classes)
    alpha = dirichlet_prior(n_cls, cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, n_cls, cfg.soft_counts)
    n = len(p.det)
    assign = np.arange(n, dtype=np.int64)
    w0, _ = p.world(poses)
    log_p0 = _base_log_density(w0, cfg.base_margin)
    history: list[dict[str, float]] = []
    locs = fbf_objects(p, poses)
    p_df, o_df, a_df = _tables(p, poses, assign, locs, {}, alpha, ev)
    _record(history, 0, n, n, 0.0, 0.0, 0)
    it_tables = [_iteration_frames(0, a_df, o_df, p_df)]
    pose_marg: dict[int, np.ndarray] = {}
    obj_marg: dict[int, np.ndarray] = {}
    keep: dict[int, bool] = {}
    prev: np.ndarray | None = None
    kernel = None if cfg.measurement_kernel == "none" else cfg.measurement_kernel
    for it in range(1, cfg.max_iters + 1):
        t0 = time.perf_counter()
        if progress:
            progress("associate", it, cfg.max_iters)
        # 1. associate
        w, c = p.world(poses)
        if cfg.covariance == "marginal" and pose_marg:
            J = _pose_jacobians(p, poses)
            P = np.stack([pose_marg[int(t)] for t in p.frame_index])
            c = c + J @ P @ np.transpose(J, (0, 2, 1))
        inp = AssociationInput(w, c, p.label, p.score, ev, alpha, cfg.dp_concentration, log_p0,
                               cfg.gate_chi2, cfg.soft_counts,
                               {k: v[: p.dim, : p.dim] for k, v in obj_marg.items()} if cfg.covariance == "marginal" else None,
                               p.frame_index if cfg.one_detection_per_frame else None)
        res = associate(inp, assign, cfg.max_sweeps)
        assign = res.assignment
        # 2. class posterior
        K = int(assign.max()) + 1 if n else 0
        counts = np.zeros((K, n_cls + 1))
        np.add.at(counts, assign, ev)
        sizes = np.bincount(assign, minlength=K)
        post = class_posterior(alpha, counts)
        # 4 (decided before the solve, so false positives never pull on the graph)
        keep = {k: bool(post[k, 0] <= cfg.tau and sizes[k] >= cfg.min_measurements) for k in range(K)}
        inlier = np.array([keep[int(k)] for k in assign]) if n else np.zeros(0, bool)
        # 3. solve
        if progress:
            progress("solve", it, cfg.max_iters)
        sol = Solution(*solve(p, poses, np.where(inlier, assign, -1), cfg, kernel, cfg.measurement_kernel_k))
        n_merged = 0
        if cfg.merge_moves:
            assign, sol, touched = split_objects(p, sol, assign, keep, ev, alpha, cfg, log_p0, kernel)
            assign, sol, n_merged = merge_objects(p, sol, assign, keep, ev, alpha, cfg, log_p0, kernel, touched)
            n_merged += len(touched) // 2
            if n_merged == 0 and prev is not None and same_partition(prev, assign):
                assign, sol, n_merged = move_passes(p, sol, assign, keep, ev, alpha, cfg, kernel)
            inlier = np.array([keep[int(k)] for k in assign]) if n else inlier
        poses, locs_kept, err, graph = sol.poses, sol.locations, sol.error, sol.graph
        if cfg.covariance == "marginal":
            pose_marg, obj_marg = graph.marginal_covariances(sorted(set(p.frame_index.tolist())), sorted(locs_kept))
        locs = dict(locs_kept)
        wn, _ = p.world(poses)
        for k in np.unique(assign).tolist():
            if not keep.get(k, False):
                locs[k] = wn[assign == k].mean(axis=0)
        p_df, o_df, a_df = _tables(p, poses, assign, locs, keep, alpha, ev)
        _record(history, it, len(locs_kept), int(inlier.sum()), err, time.perf_counter() - t0, res.n_changed + n_merged)
        it_tables.append(_iteration_frames(it, a_df, o_df, p_df))
        if prev is not None and same_partition(prev, assign):
            break
        prev = assign.copy()
    if kernel is not None and n:
        # The kernel guards the association phase; the map is the Gaussian MAP given the final association.
        inlier = np.array([keep.get(int(k), False) for k in assign])
        poses, locs_kept, err, _ = solve(p, poses, np.where(inlier, assign, -1), cfg)
        locs.update(locs_kept)
        p_df, o_df, a_df = _tables(p, poses, assign, locs, keep, alpha, ev)
        it_tables[-1] = _iteration_frames(len(it_tables) - 1, a_df, o_df, p_df)
        history[-1]["graph_error"] = max(err, 0.0)
    return _finish(p, poses, assign, locs, keep, alpha, ev, "np-graph", history, it_tables)


def _log_mvbeta(a: np.ndarray) -> float:
    return float(gammaln(a).sum() - gammaln(a.sum()))


@dataclass
class Solution:
    """A solved graph: poses, object locations, the graph error and the graph (for marginals)."""

    poses: np.ndarray
    locations: dict[int, np.ndarray]
    error: float
    graph: PoseGraph


def _objects_now(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                 alpha: np.ndarray) -> tuple[list[int], dict[int, np.ndarray], dict[int, np.ndarray], dict[int, int]]:
    """The kept, solved objects with their members, label counts and most likely class."""
    kept = sorted(k for k, v in keep.items() if v and k in sol.locations)
    members = {k: np.flatnonzero(assign == k) for k in kept}
    counts = {k: ev[members[k]].sum(axis=0) for k in kept}
    label = {k: int(np.argmax(class_posterior(alpha, counts[k])[0][1:])) for k in kept}
    return kept, members, counts, label


def _trial(p: Problem, sol: Solution, trial: np.ndarray, keep: dict[int, bool], cfg: OptimizeConfig,
           kernel: str | None) -> Solution:
    """Re-solve from `sol` with a proposed association (objects not kept are left out)."""
    inl = np.array([keep.get(int(k), False) for k in trial])
    return Solution(*solve(p, sol.poses, np.where(inl, trial, -1), cfg, kernel, cfg.measurement_kernel_k))


def _occam(Pa: np.ndarray, Pb: np.ndarray, Pab: np.ndarray, log_p0: float) -> float:
    """Laplace log ratio of one object at covariance Pab over two at Pa and Pb (base measure p0)."""
    d = len(Pa)
    return float(-log_p0 - 0.5 * d * np.log(2 * np.pi) + 0.5 * np.linalg.slogdet(Pab)[1]
                 - 0.5 * np.linalg.slogdet(Pa)[1] - 0.5 * np.linalg.slogdet(Pb)[1])


def _join_prior(n_joined: int, na: int, nb: int, c_joined: np.ndarray, ca: np.ndarray, cb: np.ndarray,
                alpha: np.ndarray, beta: float) -> float:
    """CRP and Dirichlet-multinomial class log ratio of one object (n_joined, c_joined) over two."""
    crp = gammaln(n_joined) - gammaln(na) - gammaln(nb) - np.log(beta)
    cls = _log_mvbeta(alpha + c_joined) - _log_mvbeta(alpha + ca) - _log_mvbeta(alpha + cb) + _log_mvbeta(alpha)
    return float(crp + cls)


def _two_groups(points: list[np.ndarray], weights: np.ndarray) -> np.ndarray:
    """2-means of segment means (weighted), seeded with the two farthest apart: True = second group."""
    P = np.array(points)
    D = np.linalg.norm(P[:, None] - P[None], axis=2)
    i, j = np.unravel_index(int(np.argmax(D)), D.shape)
    c = np.stack([P[i], P[j]])
    g = np.zeros(len(P), bool)
    for _ in range(10):
        g_new = np.linalg.norm(P - c[1], axis=1) < np.linalg.norm(P - c[0], axis=1)
        if g_new.all() or not g_new.any() or (g_new == g).all():
            g = g_new
            break
        g = g_new
        c = np.stack([np.average(P[~g], axis=0, weights=weights[~g]), np.average(P[g], axis=0, weights=weights[g])])
    return g


def split_objects(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                  alpha: np.ndarray, cfg: OptimizeConfig, log_p0: float,
                  kernel: str | None) -> tuple[np.ndarray, Solution, set[int]]:
    """Split moves tested by re-solving: the reverse of `merge_objects` for objects that hold two.

    An object whose measurements do not fit one location after the solve (their normalized
    innovation squared fails the chi-square test at `split_gate`) is cut into its passes (runs of
    frames without a gap over `pass_gap`), the passes are grouped in two by 2-means of their
    world positions, and the split is kept when the log ratio of split over joined (the merge
    ratio with its sign turned, P_a ~ P n / n_a) is positive. Returns the objects it touched."""
    d = p.dim
    kept, members, _, _ = _objects_now(p, sol, assign, keep, ev, alpha)
    touched: set[int] = set()
    if not kept:
        return assign, sol, touched
    _, obj_marg = sol.graph.marginal_covariances([], kept)
    w, c = p.world(sol.poses)
    next_id = int(assign.max()) + 1
    for k in kept:
        idx = members[k]
        if len(idx) < 4:
            continue
        r = w[idx] - sol.locations[k][:d]
        nis = float(np.einsum("ni,nij,nj->", r, np.linalg.inv(c[idx]), r))
        if chi2.sf(nis, d * (len(idx) - 1)) > 1.0 - cfg.split_gate:
            continue
        segs = _passes(p.frame_index, idx, cfg.pass_gap)
        if len(segs) < 2:
            continue
        g = _two_groups([w[s].mean(axis=0) for s in segs], np.array([len(s) for s in segs], float))
        second = np.concatenate([s for s, gi in zip(segs, g, strict=True) if gi]) if g.any() else np.zeros(0, int)
        if len(second) < 2 or len(idx) - len(second) < 2:
            continue
        trial = assign.copy()
        trial[second] = next_id
        keep[next_id] = True
        new = _trial(p, sol, trial, keep, cfg, kernel)
        n_all, nb = len(idx), len(second)
        na = n_all - nb
        P = obj_marg[k][:d, :d]
        cb = ev[second].sum(axis=0)
        ca = ev[idx].sum(axis=0) - cb
        joined = _occam(P * n_all / na, P * n_all / nb, P, log_p0) + _join_prior(n_all, na, nb, ca + cb, ca, cb, alpha,
                                                                                  cfg.dp_concentration)
        if -(new.error - sol.error) - joined > 0:
            assign, sol = trial, new
            touched.update((k, next_id))
            next_id += 1
        else:
            del keep[next_id]
    return assign, sol, touched


def _passes(frame_index: np.ndarray, idx: np.ndarray, gap: int) -> list[np.ndarray]:
    """The members `idx` cut into passes: runs of frames without a gap over `gap` frames."""
    order = idx[np.argsort(frame_index[idx], kind="stable")]
    return np.split(order, np.flatnonzero(np.diff(frame_index[order]) > gap) + 1)


def move_passes(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                alpha: np.ndarray, cfg: OptimizeConfig, kernel: str | None) -> tuple[np.ndarray, Solution, int]:
    """Pass moves, tried once the association has settled: give one pass of an object (a run of its
    frames, see `pass_gap`) to another object of the same class when the re-solved graph says so.

    Where a pass sits at the loose end of the trajectory, the graph can bend that end to make any
    nearby object of its class fit, and neither the association sweeps nor split and merge moves
    can tell; the odometry before it can. The log ratio is -(E_moved - E) + the CRP ratio
    log G(n_a - m) + log G(n_b + m) - log G(n_a) - log G(n_b) + the class evidence ratio (the
    number of objects is unchanged). Candidates are ordered by the distance between the two
    objects, at most `max_merge_trials` re-solves per call, each object in at most one move."""
    kept, members, counts, label = _objects_now(p, sol, assign, keep, ev, alpha)
    trials = []
    for a in kept:
        passes = _passes(p.frame_index, members[a], cfg.pass_gap)
        if len(passes) < 2:
            continue
        for seg in passes:
            if len(seg) < 3:
                continue
            for b in kept:
                if b != a and label[b] == label[a] and not np.isin(p.frame_index[seg], p.frame_index[members[b]]).any():
                    dist = float(np.linalg.norm(sol.locations[a] - sol.locations[b]))
                    trials.append((dist, a, b, seg))
    trials.sort(key=lambda t: (t[0], t[1], t[2], int(t[3][0])))
    used: set[int] = set()
    moved = 0
    for _, a, b, seg in trials[: cfg.max_merge_trials]:
        if a in used or b in used:
            continue
        trial = assign.copy()
        trial[seg] = b
        new = _trial(p, sol, trial, keep, cfg, kernel)
        m, na, nb = len(seg), len(members[a]), len(members[b])
        crp = gammaln(na - m) + gammaln(nb + m) - gammaln(na) - gammaln(nb)
        cs = ev[seg].sum(axis=0)
        cls = (_log_mvbeta(alpha + counts[a] - cs) + _log_mvbeta(alpha + counts[b] + cs)
               - _log_mvbeta(alpha + counts[a]) - _log_mvbeta(alpha + counts[b]))
        if -(new.error - sol.error) + crp + cls > 0:
            assign, sol = trial, new
            used.update((a, b))
            moved += 1
    return assign, sol, moved


def merge_objects(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                  alpha: np.ndarray, cfg: OptimizeConfig, log_p0: float, kernel: str | None,
                  exclude: set[int] | None = None) -> tuple[np.ndarray, Solution, int]:
    """Merge moves tested by re-solving the graph: join two kept objects of one class when the joint
    posterior of the merged partition, with poses and locations re-optimized, is higher.

    Single-measurement sweeps cannot move a whole cluster across the gap that drift left between
    two passes over one object; once both sides are solved as separate objects the graph keeps
    them apart. The log ratio of merged over separate is
      -(E_merged - E_separate)        profile likelihood: gtsam's error after LM from the current solution
      + Occam:  -log p0 - d/2 log 2pi + 1/2 log|P_ab| - 1/2 log|P_a| - 1/2 log|P_b|   (Laplace, one object fewer)
      + CRP:    log G(n_a + n_b) - log G(n_a) - log G(n_b) - log beta
      + class:  Dirichlet-multinomial evidence of the joined label counts over the separate ones,
    with P_a, P_b gtsam's marginals and P_ab = (P_a^-1 + P_b^-1)^-1. Where both objects have a
    detection in one frame (one of them is a stray: a false positive or another object's), the
    smaller object's detection there leaves the merged one and becomes an object of its own, which
    the ratio pays for (log beta + log p0 + its Laplace term). Candidates: kept objects with the same
    most likely class within `merge_radius` meters or the `merge_gate` chi-square gate of their
    marginals, tried closest first, each object in at most one merge per call.
    """
    d = p.dim
    kept, members, counts, label = _objects_now(p, sol, assign, keep, ev, alpha)
    if len(kept) < 2:
        return assign, sol, 0
    _, obj_marg = sol.graph.marginal_covariances([], kept)
    frames = {k: p.frame_index[members[k]] for k in kept}
    thresh = chi2.ppf(cfg.merge_gate, d)
    pairs = []
    for n, a in enumerate(kept):
        for b in kept[n + 1:]:
            if label[a] != label[b]:
                continue
            r = sol.locations[a][:d] - sol.locations[b][:d]
            S = obj_marg[a][:d, :d] + obj_marg[b][:d, :d]
            dist = float(np.linalg.norm(r))
            if dist <= cfg.merge_radius or float(r @ np.linalg.solve(S, r)) <= thresh:
                pairs.append((dist, a, b))
    used: set[int] = set(exclude or ())
    merged = 0
    _, wcov = p.world(sol.poses)
    next_id = int(assign.max()) + 1
    for _, a, b in sorted(pairs)[: cfg.max_merge_trials]:
        if a in used or b in used:
            continue
        small, big = (a, b) if len(members[a]) < len(members[b]) else (b, a)
        clash = members[small][np.isin(frames[small], frames[big])]
        if len(clash) > max(2, 0.05 * len(members[small])):
            continue
        trial = np.where(assign == b, a, assign)
        stray = np.arange(next_id, next_id + len(clash))
        trial[clash] = stray
        new = _trial(p, sol, trial, keep, cfg, kernel)
        Pa, Pb = obj_marg[a][:d, :d], obj_marg[b][:d, :d]
        occam = _occam(Pa, Pb, np.linalg.inv(np.linalg.inv(Pa) + np.linalg.inv(Pb)), log_p0)
        strays = sum(np.log(cfg.dp_concentration) + log_p0 + 0.5 * d * np.log(2 * np.pi)
                     + 0.5 * np.linalg.slogdet(wcov[i])[1] for i in clash)
        na, nb = len(members[a]), len(members[b])
        prior = _join_prior(na + nb - len(clash), na, nb, counts[a] + counts[b] - ev[clash].sum(axis=0),
                            counts[a], counts[b], alpha, cfg.dp_concentration)
        if -(new.error - sol.error) + occam + strays + prior > 0:
            assign, sol = trial, new
            keep[b] = False
            keep.update({int(k): False for k in stray})  # the strays are not solved: the next association places them
            next_id += len(clash)
            used.update((a, b))
            merged += 1
    return assign, sol, merged


def _single_solve(p: Problem, poses: np.ndarray, assign: np.ndarray, cfg: OptimizeConfig, method: str,
                  robust: str | None = None) -> MapResult:
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    t0 = time.perf_counter()
    poses, locs, err, _ = solve(p, poses, assign, cfg, robust)
    history: list[dict[str, float]] = []
    pose_df, obj_df, assoc = _tables(p, poses, assign, locs, {}, alpha, ev)
    _record(history, 1, len(obj_df), int((assign >= 0).sum()), err, time.perf_counter() - t0, 0)
    return _finish(p, poses, assign, locs, {}, alpha, ev, method, history, [_iteration_frames(1, assoc, obj_df, pose_df)])


def run_r_slam(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """Robust SLAM: every measurement of a class tied to that class's one landmark by a robust kernel."""
    return _single_solve(p, poses, p.label.astype(np.int64) - 1, cfg, "r-slam", cfg.robust_kernel)


def run_oracle(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """The true association (gt_object; -1 = false positive, left out)."""
    if p.gt_object is None:
        raise MethodError("the oracle needs a log with a gt_object column (true object of each measurement)")
    return _single_solve(p, poses, p.gt_object.astype(np.int64), cfg, "oracle")


def run_nn(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """Greedy nearest neighbour in time order with a chi-square gate and matching labels, then one solve."""
    w, c = p.world(poses)
    thresh = chi2.ppf(cfg.gate_chi2, p.dim)
    means: list[np.ndarray] = []
    sizes: list[int] = []
    sums: list[np.ndarray] = []
    csum: list[np.ndarray] = []
    labels: list[int] = []
    assign = np.full(len(w), -1, dtype=np.int64)
    for i in np.argsort(p.frame_index, kind="stable"):
        best = -1
        if means:
            mu = np.array(means)
            cnt = np.array(sizes, dtype=float)
            S = c[i][None] + np.array(csum) / cnt[:, None, None] ** 2
            r = w[i][None] - mu
            m2 = np.einsum("ki,kij,kj->k", r, np.linalg.inv(S), r)
            m2[np.array(labels) != p.label[i]] = np.inf
            j = int(np.argmin(m2))
            if m2[j] <= thresh:
                best = j
        if best < 0:
            means.append(w[i].copy())
            sums.append(w[i].copy())
            csum.append(c[i].copy())
            labels.append(int(p.label[i]))
            sizes.append(1)
            best = len(means) - 1
        else:
            sums[best] += w[i]
            csum[best] += c[i]
            sizes[best] += 1
            means[best] = sums[best] / sizes[best]
        assign[i] = best
    return _single_solve(p, poses, assign, cfg, "nn")


# the order tables and figures list the methods in: baselines first, then np-graph, then the bound
METHOD_ORDER = ("ol", "r-slam", "nn", "np-graph", "oracle")

METHODS: dict[str, Callable[[Problem, np.ndarray, OptimizeConfig, Progress | None], MapResult]] = {
    "np-graph": run_np_graph,
    "ol": run_ol,
    "r-slam": run_r_slam,
    "nn": run_nn,
    "oracle": run_oracle,
}


def optimize(log: MeasurementLog, init_poses: pd.DataFrame, cfg: OptimizeConfig,
             progress: Progress | None = None) -> MapResult:
    """Run one method on a log, starting from the initialization's poses."""
    p = prepare(log, cfg)
    poses = init_poses.sort_values("frame")[POSE_COLUMNS].to_numpy(dtype=float)
    if len(poses) != len(p.odometry):
        raise MethodError("the initialization's poses do not match the log's frames")
    return METHODS[cfg.method](p, poses, cfg, progress)

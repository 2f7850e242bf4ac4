"""The problem the methods solve: a measurement log as arrays (prepare), and step 3 of the method,
the factor-graph solve given an association (solve -> Solution).
Each object's marginal covariance from the solved graph is `covariances`'."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.bearings import is_bearing_log, place_bearings
from npslam_cli.core.geometry import POSE_COLUMNS, rotate_covariances, sensor_to_world, to_matrices
from npslam_cli.core.graph import PoseGraph
from npslam_cli.io.artifacts import MeasurementLog, cov_matrices
from npslam_cli.timing import timed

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
    sensor_range: float | None = None  # dataset.json sensor: where an object can be seen from a pose
    sensor_fov: float | None = None  # full horizontal field of view (rad)
    p_detect: float | None = None  # chance such an object is detected in a frame (None: no negative evidence)
    # the covariance each measurement factor is built with, where it is not `cov` (looks.look_factor_covariances:
    # the error a look shares, spread over its factors); the association always uses `cov`
    graph_cov: np.ndarray | None = field(default=None, repr=False)
    # (N, 3, 3) sensor frame: the covariance of the error each detection's look shares (looks.py; None: no such
    # error). A detection against an object other looks made is off by its own noise plus this
    shared_cov: np.ndarray | None = field(default=None, repr=False)
    _factors: dict[str, Any] = field(default_factory=dict, repr=False)  # gtsam's factor parts with this noise
    # the parts no noise changes (bearings and ranges, relative motions): shared by the problems `replace` derives
    # with another noise, and to be reset with new offsets or odometry
    _geometry: dict[str, Any] = field(default_factory=dict, repr=False)
    # a bearing log's rays that were not placed (core.bearings): their detections, and why (each is an outlier of
    # every map); None for a position log
    unplaced: pd.DataFrame | None = field(default=None, repr=False)
    placement: dict[str, Any] | None = field(default=None, repr=False)
    # a bearing log's placed rays: the error each ray's track shares (its triangulated depth, (N, 3, 3) sensor frame)
    # and the track's size n. Their looks are the tracks: `shared_cov` is that error and each factor carries n times
    # it (`graph_cov`), so a track's n factors hold its depth once (looks.py's model, the error known, not fitted)
    track_shared: np.ndarray | None = field(default=None, repr=False)
    track_size: np.ndarray | None = field(default=None, repr=False)
    # the last `solve`'s result: its graph gives the final map's object marginals (tables.finish) without a
    # second factorisation when the map is that solve's
    last_solution: Solution | None = field(default=None, repr=False, compare=False)

    def per_class(self, values: dict[str, float]) -> np.ndarray:
        """One value per measurement from one per class name (1 for a class not named)."""
        out = np.ones(len(self.det))
        for name, v in values.items():
            out[self.label == self.classes.index(name) + 1] = v
        return out

    def measurement_model(self, i: int) -> Any:
        """gtsam's bearing, range and noise of measurement i (built once, shared by every solve; the bearing and
        range once for every noise the problem is given)."""
        cache = self._factors.setdefault("meas", [None] * len(self.det))
        if cache[i] is None:
            rays = self._geometry.setdefault("rays", [None] * len(self.det))
            if rays[i] is None:
                rays[i] = self._helper().ray(self.offset[i])
            bearing, r, J = rays[i]
            cache[i] = (bearing, r, self._helper().ray_noise(J, self.factor_cov(i)))
        return cache[i]

    @property
    def factor_covs(self) -> np.ndarray:
        """(N, 3, 3) the covariance of each measurement's factor in the graph."""
        return self.cov if self.graph_cov is None else self.graph_cov

    def factor_cov(self, i: int) -> np.ndarray:
        """The covariance of measurement i's factor in the graph."""
        return self.factor_covs[i]

    def odometry_step(self, t: int) -> Any:
        """gtsam's relative motion and noise from frame t-1 to frame t (the motion built once for every noise the
        problem is given, the noise once)."""
        motions = self._geometry.setdefault("motions", [None] * len(self.odometry))
        if motions[t] is None:
            motions[t] = self._helper().motion(self.odometry[t - 1], self.odometry[t])
        noise = self._factors.get("odom_noise")
        if noise is None:
            noise = self._factors["odom_noise"] = self._helper().motion_noise(self.sigma_xy, self.sigma_theta)
        return motions[t], noise

    def _helper(self) -> PoseGraph:
        helper = self._geometry.get("helper")
        if helper is None:
            helper = self._geometry["helper"] = PoseGraph(self.planar)
        return helper

    @property
    def dim(self) -> int:
        return 2 if self.planar else 3

    @property
    def detection_covs(self) -> np.ndarray:
        """(N, 3, 3) the noise of each detection against an object: its own and the error its look shares."""
        return self.cov if self.shared_cov is None else self.cov + self.shared_cov

    def world(self, poses: np.ndarray, factors: bool = False, shared: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """World points and world covariances of every measurement under `poses` (`factors`: the covariances the
        graph's factors are built with, `factor_cov`; `shared`: with the error a look shares, `detection_covs`)."""
        T = to_matrices(poses)[self.frame_index]
        w = sensor_to_world(T, self.offset)
        c = rotate_covariances(T, self.factor_covs if factors else self.detection_covs if shared else self.cov)
        d = self.dim
        return w[:, :d], c[:, :d, :d]


def prepare(log: MeasurementLog, cfg: OptimizeConfig) -> Problem:
    """Arrays for the solver from a measurement log (sigmas: config, then dataset.json, then defaults). A bearing
    log's rays are placed first (core.bearings); the rays left unplaced are `Problem.unplaced`."""
    placed = None
    if is_bearing_log(log):
        placed = place_bearings(log, cfg.bearing)
        log = placed.log
    noise = log.dataset.get("noise", {})
    sensor = log.dataset.get("sensor", {})
    p_detect = cfg.p_detect or sensor.get("p_detect")
    sigma_xy = cfg.noise.odom_sigma_xy or noise.get("odom_sigma_xy") or DEFAULT_ODOM_SIGMA_XY
    sigma_th = cfg.noise.odom_sigma_theta or noise.get("odom_sigma_theta") or DEFAULT_ODOM_SIGMA_THETA
    meas_sigma = cfg.noise.meas_sigma or noise.get("meas_sigma") or DEFAULT_MEAS_SIGMA
    m = log.measurements.sort_values("det").reset_index(drop=True)
    odom = log.odometry
    row_of = pd.Series(np.arange(len(odom)), index=odom["frame"].to_numpy())
    classes = list(log.dataset["classes"])
    lab = {c: n + 1 for n, c in enumerate(classes)}
    cov = cov_matrices(m, float(meas_sigma), log.planar)
    shared = None if placed is None else placed.shared
    if shared is not None:
        cov = cov - shared  # the lifted log's cov is own + shared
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
        sensor_range=float(sensor["max_range"]) if "max_range" in sensor else None,
        sensor_fov=float(np.radians(sensor["fov_deg"])) if "fov_deg" in sensor else None,
        p_detect=float(p_detect) if p_detect else None,
        unplaced=None if placed is None else placed.unplaced, placement=None if placed is None else placed.summary,
        track_shared=shared, track_size=None if placed is None else placed.track_size,
        shared_cov=shared, graph_cov=track_factor_covariances(cov, shared, None if placed is None else placed.track_size),
    )


def track_factor_covariances(cov: np.ndarray, shared: np.ndarray | None, size: np.ndarray | None) -> np.ndarray | None:
    """A bearing log's factor covariances: each ray's own noise and n times the error its track of n shares (None
    for a position log)."""
    if shared is None or size is None:
        return None
    return np.asarray(cov + shared * size[:, None, None])


@dataclass(frozen=True)
class GraphNoise:
    """The noise of the graph a method solves, where it is not the problem's: odometry and measurement sigmas
    (None: the problem's, each measurement with its own covariance; mu2016: its published constants) and a
    robust kernel on every measurement factor (r-slam's; None: Gaussian)."""

    odom_sigma_xy: float | None = None
    odom_sigma_theta: float | None = None
    meas_sigma: float | None = None
    robust: str | None = None
    robust_k: float = 1.0


@dataclass
class Solution:
    """A solved graph: poses, object locations, the graph error, the graph (for marginals), the
    association it was solved for (-1 = left out) and the noise it was built with."""

    poses: np.ndarray
    locations: dict[int, np.ndarray]
    error: float
    graph: PoseGraph
    assign: np.ndarray | None = None
    noise: GraphNoise = GraphNoise()


@timed("solve")
def solve(p: Problem, poses: np.ndarray, assign: np.ndarray, cfg: OptimizeConfig,
          robust: str | None = None, robust_k: float | None = None) -> Solution:
    """Poses and object locations given the association (assign = -1 leaves a measurement out)."""
    g = PoseGraph(p.planar)
    rows = assign.copy()
    g.rows_of = lambda k: np.flatnonzero(rows == k)
    for t, row in enumerate(poses):
        g.add_pose(t, row)
    g.add_prior(0, p.odometry[0], p.prior_sigma)
    for t in range(1, len(poses)):
        g.add_odometry(t - 1, t, p.odometry[t - 1], p.odometry[t], p.sigma_xy, p.sigma_theta, p.odometry_step(t))
    w, _ = p.world(poses)
    ids = np.unique(assign[assign >= 0])
    for k in ids:
        loc = np.zeros(3)
        loc[: p.dim] = np.median(w[assign == k], axis=0) if robust else w[assign == k].mean(axis=0)
        g.add_object(int(k), loc)
    k_robust = cfg.robust_k if robust_k is None else robust_k
    for i in np.flatnonzero(assign >= 0):
        g.add_measurement(int(p.frame_index[i]), int(assign[i]), p.offset[i], p.factor_cov(int(i)), robust, k_robust,
                          p.measurement_model(int(i)))
    err = g.optimize(cfg.lm_max_iterations)
    objs = g.objects()
    sol = Solution(g.poses(), {int(k): objs[n] for n, k in enumerate(g.object_ids)}, err, g, assign.copy(),
                   GraphNoise(robust=robust, robust_k=k_robust) if robust else GraphNoise())
    p.last_solution = sol
    return sol


def base_log_density(w: np.ndarray, margin: float) -> float:
    """log p0: uniform over the mapped area (or volume), with a margin."""
    ext = w.max(axis=0) - w.min(axis=0) + 2.0 * margin
    return float(-np.sum(np.log(np.maximum(ext, 1e-3))))


def extent_prior(w: np.ndarray, cfg: OptimizeConfig) -> tuple[OptimizeConfig, float]:
    """log p0 (uniform over the mapped extent A) and the config whose concentration is beta * A / dp_extent.

    A new object's prior weight is beta p0 (a new table times where it may be), so with a fixed beta it falls as
    1 / A: on a 100-tile map (A = 21,000 m²) every merge and loop closure would gain log(A / 157) = 4.9 nats over
    the paper's room for the map's size alone, whatever the objects around it (docs/method.md). A concentration
    that grows with the extent keeps beta p0 = beta / dp_extent, a prior density of objects per m² (m³), the same
    on any map: the DP then behaves locally like a Poisson process of objects, as the field's random-finite-set
    maps state a birth intensity per unit area."""
    log_p0 = base_log_density(w, cfg.base_margin)
    return cfg.model_copy(update={"dp_concentration": cfg.dp_concentration * float(np.exp(-log_p0)) / cfg.dp_extent}), log_p0


@timed("solve")
def solve_incremental(p: Problem, poses: np.ndarray, assign: np.ndarray, cfg: OptimizeConfig, chunk: int = 50) -> Solution:
    """The same MAP as `solve`, built a chunk of frames at a time with ISAM2 (each chunk initialised
    from the solved pose before it), then refined by one batch LM: on a long log batch LM from dead
    reckoning starts outside its basin."""
    from npslam_cli.core.geometry import from_matrices
    from npslam_cli.core.graph import IncrementalGraph

    g = IncrementalGraph(p.planar)
    g.rows_of = lambda k: np.flatnonzero(assign == k)
    rel = np.linalg.inv(to_matrices(p.odometry)[:-1]) @ to_matrices(p.odometry)[1:]
    g.add_pose(0, p.odometry[0])
    g.add_prior(0, p.odometry[0], p.prior_sigma)
    order = np.argsort(p.frame_index, kind="stable")
    order = order[assign[order] >= 0]
    seen: set[int] = set()
    pos = 0
    T = to_matrices(p.odometry[:1])[0]
    n = len(p.odometry)
    for t0 in range(1, max(n, 2), chunk):
        t1 = min(t0 + chunk, n)
        T = g.pose_matrix(t0 - 1)
        for t in range(t0, t1):
            T = T @ rel[t - 1]
            g.add_pose(t, from_matrices(T[None])[0])
            g.add_odometry(t - 1, t, p.odometry[t - 1], p.odometry[t], p.sigma_xy, p.sigma_theta, p.odometry_step(t))
        while pos < len(order) and p.frame_index[order[pos]] < t1:
            i = int(order[pos])
            k = int(assign[i])
            if k not in seen:
                Ti = g.pose_matrix(int(p.frame_index[i]))
                g.add_object(k, Ti[:3, :3] @ p.offset[i] + Ti[:3, 3])
                seen.add(k)
            g.add_measurement(int(p.frame_index[i]), k, p.offset[i], p.factor_cov(i), model=p.measurement_model(i))
            pos += 1
        g.update()
    g.solve_all()
    init = from_matrices(g.pose_matrices())
    if n == 1:
        init = p.odometry.copy()
    return solve(p, init, assign, cfg)

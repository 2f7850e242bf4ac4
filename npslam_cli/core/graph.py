"""The gtsam factor graph behind a small wrapper, so association code never touches gtsam types.

Poses are Pose2 (planar logs) or Pose3; objects are Point2 or Point3. A pose-to-object position
measurement (a centroid in the sensor frame with a Cartesian covariance) becomes a native
BearingRangeFactor with the covariance carried into bearing/range by first-order propagation.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any, TypeVar

import gtsam
import numpy as np

from npslam_cli.core.geometry import from_matrices, planar
from npslam_cli.timing import part


def pose2_matrices(xyt: np.ndarray) -> np.ndarray:
    """(N, 4, 4) homogeneous matrices of (N, 3) planar poses x, y, theta (gtsam.utilities.extractPose2's rows)."""
    c, s = np.cos(xyt[:, 2]), np.sin(xyt[:, 2])
    T = np.tile(np.eye(4), (len(xyt), 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, :2, 3] = xyt[:, :2]
    return T

X = gtsam.symbol_shorthand.X
_CHR_SHIFT, _INDEX_MASK = 56, (1 << 56) - 1  # a gtsam Symbol key: its character above bit 56, its index below
L = gtsam.symbol_shorthand.L

# --- variables gtsam finds indeterminate: held with a weak prior where it happens ----------------------------
#
# gtsam raises IndeterminantLinearSystemException ("... (Symbol: l437)") when one variable's factors are too poorly
# conditioned to eliminate. One such object (or pose) must not end a run of thousands: the graph holds that
# variable with a weak prior at its current estimate (HOLD_SIGMA: a position known only to a few metres, so the
# factors that determine it still decide where it is) and tries again; each hold is recorded (`held`). A graph
# where more than MAX_HOLDS variables fail is broken as a whole (odometry too weak, every covariance
# near-singular): the first error is raised, for the CLI to explain.

HOLD_SIGMA = 10.0  # m (and rad for a pose's heading): far weaker than any measurement, strong enough to factor
MAX_HOLDS = 8  # per graph
_INDETERMINATE = re.compile(r"Indeterminate linear system.*?\(Symbol: ([A-Za-z])(\d+)\)", re.DOTALL)


def indeterminate_variable(exc: BaseException) -> tuple[str, int] | None:
    """('x', pose) or ('l', object) that gtsam's indeterminate-system error names; None for any other error."""
    m = _INDETERMINATE.search(str(exc))
    return (m.group(1).lower(), int(m.group(2))) if m else None


@dataclass
class Held:
    """A variable a graph held with a weak prior: 'x' (pose row) or 'l' (object id of the graph), where gtsam found
    it indeterminate (`batch solve`, `marginals`, `ISAM2 update`), and the measurements of that object (rows of
    the problem, when the caller knows them)."""

    kind: str
    index: int
    where: str
    rows: np.ndarray | None = None
    remedy: str = "weak prior"  # or "QR": ISAM2 refactored with QR instead of Cholesky, nothing held


_HELD: ContextVar[list[Held] | None] = ContextVar("npslam_held", default=None)
_REMEDIES: ContextVar[bool] = ContextVar("npslam_remedies", default=True)


@contextmanager
def collect_held(remedies: bool = True) -> Iterator[list[Held]]:
    """Collect the variables held by the graphs built inside the block (`remedies` False: hold none, gtsam's
    errors propagate, for inputs that are broken as a whole and whose error the CLI explains)."""
    out: list[Held] = []
    token, token_r = _HELD.set(out), _REMEDIES.set(remedies)
    try:
        yield out
    finally:
        _HELD.reset(token)
        _REMEDIES.reset(token_r)


_T = TypeVar("_T")


_KERNELS: dict[str, Any] = {
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "dcs": gtsam.noiseModel.mEstimator.DCS,
    "gemanmcclure": gtsam.noiseModel.mEstimator.GemanMcClure,
}


class PoseGraph:
    """Poses, objects, odometry and pose-to-object factors; Levenberg-Marquardt; marginals."""

    def __init__(self, planar: bool) -> None:
        self.planar = planar
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.pose_ids: list[int] = []
        self.object_ids: list[int] = []
        self._marginals: gtsam.Marginals | None = None
        self.held: list[Held] = []
        self.rows_of: Callable[[int], np.ndarray] | None = None  # an object's measurements (rows), for `held`

    # -- variables -------------------------------------------------------------------------
    def add_pose(self, i: int, pose: np.ndarray) -> None:
        """A pose variable initialised from a `x y z qx qy qz qw` row."""
        self.values.insert(X(i), self._pose(pose))
        self.pose_ids.append(i)

    def add_object(self, k: int, position: np.ndarray) -> None:
        """An object location variable."""
        p = np.asarray(position, dtype=float)
        self.values.insert(L(k), gtsam.Point2(p[0], p[1]) if self.planar else gtsam.Point3(*p[:3]))
        self.object_ids.append(k)

    def _pose(self, row: np.ndarray) -> Any:
        x, y, z, qx, qy, qz, qw = (float(v) for v in row[:7])
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw) or 1.0
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
        if self.planar:  # the heading of the quaternion, as geometry.yaw_of, in scalar math (called per factor)
            return gtsam.Pose2(x, y, math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))
        return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), gtsam.Point3(x, y, z))

    # -- factors ---------------------------------------------------------------------------
    def add_prior(self, i: int, pose: np.ndarray, sigma: float) -> None:
        """Fix the gauge: a tight prior on one pose."""
        dim = 3 if self.planar else 6
        noise = gtsam.noiseModel.Isotropic.Sigma(dim, sigma)
        if self.planar:
            self.graph.add(gtsam.PriorFactorPose2(X(i), self._pose(pose), noise))
        else:
            self.graph.add(gtsam.PriorFactorPose3(X(i), self._pose(pose), noise))

    def odometry_step(self, pose_i: np.ndarray, pose_j: np.ndarray, sigma_xy: float, sigma_theta: float) -> tuple[Any, Any]:
        """The relative motion from pose i to pose j and its noise model (what a between-factor holds)."""
        rel = self._pose(pose_i).between(self._pose(pose_j))
        sig = [sigma_xy, sigma_xy, sigma_theta] if self.planar else [sigma_theta] * 3 + [sigma_xy] * 3
        return rel, gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))

    def add_odometry(self, i: int, j: int, pose_i: np.ndarray, pose_j: np.ndarray,
                     sigma_xy: float, sigma_theta: float, step: tuple[Any, Any] | None = None) -> None:
        """A between-factor for the relative motion from pose i to pose j (`step`: odometry_step's, when cached)."""
        rel, noise = step or self.odometry_step(pose_i, pose_j, sigma_xy, sigma_theta)
        self.graph.add((gtsam.BetweenFactorPose2 if self.planar else gtsam.BetweenFactorPose3)(X(i), X(j), rel, noise))

    def bearing_range(self, offset: np.ndarray, cov: np.ndarray) -> tuple[Any, float, Any]:
        """A position measurement as gtsam's bearing, range and Gaussian noise (the Cartesian covariance
        carried into bearing/range to first order)."""
        o = np.asarray(offset, dtype=float)
        if self.planar:
            x, y = o[0], o[1]
            r = max(float(np.hypot(x, y)), 1e-6)
            J = np.array([[-y / r**2, x / r**2], [x / r, y / r]])
            S = J @ cov[:2, :2] @ J.T
            return gtsam.Rot2.fromAngle(np.arctan2(y, x)), r, gtsam.noiseModel.Gaussian.Covariance(S + np.eye(2) * 1e-12)
        r = max(float(np.linalg.norm(o[:3])), 1e-6)
        u = gtsam.Unit3(gtsam.Point3(*o[:3]))
        B = u.basis()
        J = np.vstack([B.T / r, (o[:3] / r)[None, :]])
        S = J @ cov @ J.T
        return u, r, gtsam.noiseModel.Gaussian.Covariance(S + np.eye(3) * 1e-12)

    def add_measurement(self, i: int, k: int, offset: np.ndarray, cov: np.ndarray,
                        robust: str | None = None, robust_k: float = 1.0,
                        model: tuple[Any, float, Any] | None = None) -> None:
        """Object k seen from pose i at `offset` (sensor frame) with Cartesian covariance `cov`
        (`model`: bearing_range's, when cached)."""
        bearing, r, noise = model or self.bearing_range(offset, cov)
        if robust:
            noise = gtsam.noiseModel.Robust.Create(_KERNELS[robust].Create(robust_k), noise)
        self.graph.add((gtsam.BearingRangeFactor2D if self.planar else gtsam.BearingRangeFactor3D)(X(i), L(k), bearing, r, noise))

    # -- variables gtsam finds indeterminate -------------------------------------------------
    def _hold_prior(self, kind: str, index: int, value: Any) -> Any:
        """The weak prior that holds variable (kind, index) at `value`."""
        if kind == "l":
            noise = gtsam.noiseModel.Isotropic.Sigma(2 if self.planar else 3, HOLD_SIGMA)
            return (gtsam.PriorFactorPoint2 if self.planar else gtsam.PriorFactorPoint3)(L(index), value, noise)
        noise = gtsam.noiseModel.Isotropic.Sigma(3 if self.planar else 6, HOLD_SIGMA)
        return (gtsam.PriorFactorPose2 if self.planar else gtsam.PriorFactorPose3)(X(index), value, noise)

    def _value(self, values: Any, kind: str, index: int) -> Any:
        key = L(index) if kind == "l" else X(index)
        if kind == "l":
            return values.atPoint2(key) if self.planar else values.atPoint3(key)
        return values.atPose2(key) if self.planar else values.atPose3(key)

    def _held(self, exc: RuntimeError, where: str, first: RuntimeError | None, remedy: str = "weak prior") -> tuple[str, int]:
        """The variable to hold for gtsam's error `exc`, or the first error again when holding cannot help."""
        var = indeterminate_variable(exc)
        done = {(h.kind, h.index) for h in self.held if h.remedy == "weak prior"}
        if var is None or var in done or len(done) >= MAX_HOLDS or not _REMEDIES.get():
            raise first or exc
        h = Held(var[0], var[1], where, self.rows_of(var[1]) if var[0] == "l" and self.rows_of is not None else None,
                 remedy)
        self.held.append(h)
        log = _HELD.get()
        if log is not None:
            log.append(h)
        return var

    def _retrying(self, where: str, run: Callable[[], _T]) -> _T:
        """`run()`, holding each variable gtsam finds indeterminate with a weak prior (in this graph) and trying again."""
        first: RuntimeError | None = None
        while True:
            try:
                return run()
            except RuntimeError as exc:
                kind, index = self._held(exc, where, first)
                first = first or exc
                self.graph.add(self._hold_prior(kind, index, self._value(self.values, kind, index)))
                self._marginals = None

    def _marginals_now(self) -> Any:
        if self._marginals is None:
            self._marginals = self._retrying("marginals", lambda: gtsam.Marginals(self.graph, self.values))
        return self._marginals

    # -- solving ---------------------------------------------------------------------------
    def error(self) -> float:
        return float(self.graph.error(self.values))

    def optimize(self, max_iterations: int = 100) -> float:
        """Levenberg-Marquardt from the current values; returns the final graph error."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-7)
        params.setAbsoluteErrorTol(1e-9)
        with part("solve"):
            self.values = self._retrying("batch solve", lambda: gtsam.LevenbergMarquardtOptimizer(
                self.graph, self.values, params).optimize())
        self._marginals = None
        return self.error()

    def poses(self) -> np.ndarray:
        """(N, 7) pose rows in the order poses were added."""
        if self.planar:
            p = [self.values.atPose2(X(i)) for i in self.pose_ids]
            return planar(np.array([q.x() for q in p]), np.array([q.y() for q in p]),
                          np.array([q.theta() for q in p]))
        return from_matrices(np.stack([self.values.atPose3(X(i)).matrix() for i in self.pose_ids]))

    def objects(self) -> np.ndarray:
        """(K, 3) object positions in the order objects were added (z = 0 when planar)."""
        out = np.zeros((len(self.object_ids), 3))
        for n, k in enumerate(self.object_ids):
            p = self.values.atPoint2(L(k)) if self.planar else self.values.atPoint3(L(k))
            out[n, : len(p)] = p
        return out

    def whitened_factors(self) -> list[tuple[str, list[tuple[str, int]], np.ndarray, np.ndarray]]:
        """Every factor linearized at the current values and whitened by its noise: its kind from its variables
        ('odometry': two poses, 'measurement': a pose and an object, 'prior': one variable), its variables
        (('x', pose) or ('l', object), in the columns' order), the whitened Jacobian A and b = minus the whitened
        error, in the order the factors were added."""
        lin = self.graph.linearize(self.values)
        out = []
        for i in range(lin.size()):
            f = lin.at(i)
            A, b = f.jacobian()
            keys = [(chr(k >> _CHR_SHIFT), k & _INDEX_MASK) for k in list(f.keys())]
            names = "".join(k for k, _ in keys)
            kind = "odometry" if names == "xx" else "measurement" if names == "xl" else "prior"
            out.append((kind, keys, np.asarray(A), np.asarray(b)))
        return out

    def marginal_covariances(self, poses: Iterable[int], objects: Iterable[int]) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """Marginal covariances of the asked poses (tangent space) and objects (position)."""
        with part("marginals"):
            m = self._marginals_now()
            return ({i: m.marginalCovariance(X(i)) for i in poses}, {k: m.marginalCovariance(L(k)) for k in objects})

    def relative_object_covariance(self, a: int, b: int) -> np.ndarray:
        """Covariance of the difference of objects a and b (from their joint marginal)."""
        with part("marginals"):
            jm = self._marginals_now().jointMarginalCovariance(gtsam.KeyVector([L(a), L(b)]))
        return np.asarray(jm.at(L(a), L(a)) + jm.at(L(b), L(b)) - jm.at(L(a), L(b)) - jm.at(L(b), L(a)))


class IncrementalGraph(PoseGraph):
    """The same variables and factors solved incrementally with gtsam's ISAM2.

    Factors and values added since the last `update` are buffered (in `graph`/`values`, the
    inherited add_* methods) and handed to ISAM2 together, so a long log is solved a chunk at a
    time, each chunk initialised from the solved estimate before it. Relative uncertainty comes
    from ISAM2's Bayes tree (`jointMarginalCovariance`), not from a full re-factorisation."""

    def __init__(self, planar: bool, relinearize_threshold: float = 0.01) -> None:
        super().__init__(planar)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        self._params = params
        self.isam = gtsam.ISAM2(params)
        self.estimate = gtsam.Values()

    def update(self, extra_steps: int = 0) -> list[Held]:
        """Push the buffered factors and values into ISAM2 (the estimate is read lazily, by key); returns the
        variables held on the way (a variable gtsam cannot eliminate: `_rebuild`)."""
        values, n_held = self.values, len(self.held)
        try:
            with part("solve"):
                self.isam.update(self.graph, values)
                for _ in range(extra_steps):
                    self.isam.update()
        except RuntimeError as first:
            exc = first
            while True:
                self._remedy(exc, "ISAM2 update", first)  # raises `first` where nothing can help
                try:
                    self._rebuild(values)
                    self._check_determined()
                    break
                except RuntimeError as again:
                    exc = again
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        return self.held[n_held:]

    def _remedy(self, exc: RuntimeError, where: str, first: RuntimeError | None) -> None:
        """What the next `_rebuild` does about gtsam's error: first QR instead of Cholesky (a long chain's
        information can be too poorly conditioned for Cholesky, which squares the condition number, while every
        variable is determined), then a weak prior on each variable QR cannot eliminate either."""
        if self._params.getFactorization() != "QR":
            self._held(exc, where, first, "QR")
            self._params.setFactorization("QR")
        else:
            self._held(exc, where, first)

    def _check_determined(self) -> None:
        """After QR took over from Cholesky: the variable Cholesky failed on has a finite marginal (QR does not
        raise on a variable its factors leave undetermined, it gives it an infinite one), else gtsam's error for it."""
        h = self.held[-1]
        key = L(h.index) if h.kind == "l" else X(h.index)
        if h.remedy == "QR" and not np.isfinite(np.asarray(self.isam.marginalCovariance(key))).all():
            raise RuntimeError(f"Indeterminate linear system (QR) (Symbol: {h.kind}{h.index})")

    def _rebuild(self, new_values: Any) -> None:
        """A new ISAM2 over every factor so far plus the weak priors of the variables held (`held`).
        ISAM2 has taken the update's factors and values in before it failed, but its Bayes tree is left half
        re-eliminated: it is refactored from scratch (one batch elimination of the whole graph, rare)."""
        factors = gtsam.NonlinearFactorGraph(self.isam.getFactorsUnsafe())
        theta = gtsam.Values(self.isam.getLinearizationPoint())
        theta.insert_or_assign(new_values)  # in case the update failed before ISAM2 took its values in
        for h in self.held:
            if h.remedy == "weak prior":
                factors.add(self._hold_prior(h.kind, h.index, self._value(theta, h.kind, h.index)))
        with part("solve"):
            isam = gtsam.ISAM2(self._params)
            isam.update(factors, theta)
        self.isam = isam

    def solved_pose_matrices(self, n: int) -> np.ndarray:
        """(n, 4, 4) the poses 0..n-1 of ISAM2's current estimate (one read of the whole estimate)."""
        est = self.isam.calculateEstimate()
        if self.planar:  # every Pose2 of the estimate in key order (X(0), X(1), ...) in one call
            return pose2_matrices(gtsam.utilities.extractPose2(est)[:n])
        return np.stack([est.atPose3(X(i)).matrix() for i in range(n)])

    def solve_all(self) -> None:
        """Read the whole estimate (for the final poses and objects)."""
        with part("solve"):
            self.estimate = self.isam.calculateEstimate()

    def object_positions(self, ids: Iterable[int]) -> dict[int, np.ndarray]:
        """Solved positions (length 3) of the asked objects."""
        out = {}
        for k in ids:
            p = self.estimate.atPoint2(L(k)) if self.planar else self.estimate.atPoint3(L(k))
            v = np.zeros(3)
            v[: len(p)] = p
            out[int(k)] = v
        return out

    def pose_matrices(self) -> np.ndarray:
        """(N, 4, 4) every solved pose, in pose-id order (one vectorised read of the estimate)."""
        if self.planar:
            return pose2_matrices(gtsam.utilities.extractPose2(self.estimate))
        p = gtsam.utilities.extractPose3(self.estimate)
        T = np.tile(np.eye(4), (len(p), 1, 1))
        T[:, :3, :3] = p[:, :9].reshape(-1, 3, 3)
        T[:, :3, 3] = p[:, 9:]
        return T

    def joint_covariance(self, poses: list[int], objects: list[int]) -> np.ndarray:
        """Joint marginal covariance of the poses (tangent) and the objects, in that order."""
        keys = [X(i) for i in poses] + [L(k) for k in objects]
        if not keys:
            return np.zeros((0, 0))
        # ISAM2's joint marginal lays its blocks out in the order the keys were asked in
        with part("marginals"):
            return self._isam_retrying(lambda: np.asarray(self.isam.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()))

    def marginal(self, kind: str, index: int) -> np.ndarray:
        """ISAM2's marginal covariance of pose ('x') or object ('l') `index`."""
        key = X(index) if kind == "x" else L(index)
        return self._isam_retrying(lambda: np.asarray(self.isam.marginalCovariance(key)))

    def _isam_retrying(self, run: Callable[[], _T]) -> _T:
        """`run()` on the Bayes tree, holding (and refactoring, `_rebuild`) a variable it finds indeterminate."""
        first: RuntimeError | None = None
        while True:
            try:
                return run()
            except RuntimeError as exc:
                self._remedy(exc, "marginals", first)
                first = first or exc
                self._rebuild(gtsam.Values())
                self._check_determined()

    def add_tie(self, a: int, b: int, sigma: float = 0.01) -> None:
        """Objects a and b are one: a zero-offset factor between them (ISAM2 cannot merge variables)."""
        d = 2 if self.planar else 3
        noise = gtsam.noiseModel.Isotropic.Sigma(d, sigma)
        if self.planar:
            self.graph.add(gtsam.BetweenFactorPoint2(L(a), L(b), gtsam.Point2(0.0, 0.0), noise))
        else:
            self.graph.add(gtsam.BetweenFactorPoint3(L(a), L(b), gtsam.Point3(0.0, 0.0, 0.0), noise))

    def pose_matrix(self, i: int) -> np.ndarray:
        """4x4 matrix of pose i (solved, or its initial value while buffered)."""
        buffered = self.values.exists(X(i))
        if self.planar:
            p = self.values.atPose2(X(i)) if buffered else self.isam.calculateEstimatePose2(X(i))
            c, s = np.cos(p.theta()), np.sin(p.theta())
            return np.array([[c, -s, 0.0, p.x()], [s, c, 0.0, p.y()], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        q = self.values.atPose3(X(i)) if buffered else self.isam.calculateEstimatePose3(X(i))
        return np.asarray(q.matrix())

    def object_position(self, k: int) -> np.ndarray:
        """Solved position of object k (length 2 or 3)."""
        p = self.isam.calculateEstimatePoint2(L(k)) if self.planar else self.isam.calculateEstimatePoint3(L(k))
        return np.asarray(p, dtype=float)

    def is_solved(self, key_object: int) -> bool:
        return bool(self.isam.valueExists(L(key_object)))

"""The batch factor graph (`PoseGraph`): poses, objects, odometry and position factors, a Levenberg-Marquardt
solve and the marginals."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import gtsam
import numpy as np

from npslam_cli.core.geometry import from_matrices, planar
from npslam_cli.core.graph.held import _HELD, _REMEDIES, HOLD_SIGMA, MAX_HOLDS, Held, indeterminate_variable
from npslam_cli.core.graph.symbols import _CHR_SHIFT, _INDEX_MASK, _KERNELS, _T, L, X
from npslam_cli.timing import part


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
        return self.motion(pose_i, pose_j), self.motion_noise(sigma_xy, sigma_theta)

    def motion(self, pose_i: np.ndarray, pose_j: np.ndarray) -> Any:
        """The relative motion from pose i to pose j."""
        return self._pose(pose_i).between(self._pose(pose_j))

    def motion_noise(self, sigma_xy: float, sigma_theta: float) -> Any:
        """An odometry step's noise model."""
        sig = [sigma_xy, sigma_xy, sigma_theta] if self.planar else [sigma_theta] * 3 + [sigma_xy] * 3
        return gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))

    def add_odometry(self, i: int, j: int, pose_i: np.ndarray, pose_j: np.ndarray,
                     sigma_xy: float, sigma_theta: float, step: tuple[Any, Any] | None = None) -> None:
        """A between-factor for the relative motion from pose i to pose j (`step`: odometry_step's, when cached)."""
        rel, noise = step or self.odometry_step(pose_i, pose_j, sigma_xy, sigma_theta)
        self.graph.add((gtsam.BetweenFactorPose2 if self.planar else gtsam.BetweenFactorPose3)(X(i), X(j), rel, noise))

    def bearing_range(self, offset: np.ndarray, cov: np.ndarray) -> tuple[Any, float, Any]:
        """A position measurement as gtsam's bearing, range and Gaussian noise (the Cartesian covariance
        carried into bearing/range to first order)."""
        bearing, r, J = self.ray(offset)
        return bearing, r, self.ray_noise(J, cov)

    def ray(self, offset: np.ndarray) -> tuple[Any, float, np.ndarray]:
        """A position measurement's bearing and range, and the Jacobian of (bearing, range) by the position."""
        o = np.asarray(offset, dtype=float)
        if self.planar:
            x, y = o[0], o[1]
            r = max(float(np.hypot(x, y)), 1e-6)
            return gtsam.Rot2.fromAngle(np.arctan2(y, x)), r, np.array([[-y / r**2, x / r**2], [x / r, y / r]])
        r = max(float(np.linalg.norm(o[:3])), 1e-6)
        u = gtsam.Unit3(gtsam.Point3(*o[:3]))
        return u, r, np.vstack([u.basis().T / r, (o[:3] / r)[None, :]])

    def ray_noise(self, J: np.ndarray, cov: np.ndarray) -> Any:
        """The Cartesian covariance carried into bearing/range (`ray`'s J), as gtsam's Gaussian noise."""
        d = J.shape[1]
        S = J @ cov[:d, :d] @ J.T
        return gtsam.noiseModel.Gaussian.Covariance(S + np.eye(len(S)) * 1e-12)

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

    def half_log_det_information(self) -> float:
        """1/2 log |H| of the information of every variable at the current values (log |R|, R the square-root
        information gtsam's elimination gives): the Laplace term of the graph's evidence (optimize.evidence)."""
        with part("marginals"):  # (linearized inside the retry: a held variable's prior is in the next try)
            return float(self._retrying("elimination", lambda: self.graph.linearize(self.values)
                                        .eliminateMultifrontal()).logDeterminant())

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

    def relative_object_covariances(self, pairs: list[tuple[int, int]]) -> list[np.ndarray]:
        """`relative_object_covariance` of every pair, from one joint marginal over all their objects (gtsam
        eliminates the graph once with them last, where each pair on its own walks the Bayes tree from its root)."""
        keys = sorted({k for ab in pairs for k in ab})
        if len(keys) < 3:
            return [self.relative_object_covariance(a, b) for a, b in pairs]
        with part("marginals"):
            jm = self._marginals_now().jointMarginalCovariance(gtsam.KeyVector([L(k) for k in keys]))
            return [np.asarray(jm.at(L(a), L(a)) + jm.at(L(b), L(b)) - jm.at(L(a), L(b)) - jm.at(L(b), L(a)))
                    for a, b in pairs]

    def relative_object_covariance(self, a: int, b: int) -> np.ndarray:
        """Covariance of the difference of objects a and b (from their joint marginal)."""
        with part("marginals"):
            jm = self._marginals_now().jointMarginalCovariance(gtsam.KeyVector([L(a), L(b)]))
        return np.asarray(jm.at(L(a), L(a)) + jm.at(L(b), L(b)) - jm.at(L(a), L(b)) - jm.at(L(b), L(a)))

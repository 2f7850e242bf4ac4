"""The incremental factor graph (`IncrementalGraph`, ISAM2): what association level 2 solves as it
replays the log, with the joint marginals its candidate tests read."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import gtsam
import numpy as np

from npslam_cli.core.graph.batch import PoseGraph
from npslam_cli.core.graph.held import Held
from npslam_cli.core.graph.symbols import _T, L, X, pose2_matrices
from npslam_cli.timing import part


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
        # Relinearize at every update (gtsam's default looks every 10th): a loop closure whose error is large beside
        # the noise (a long loop under odometry noisier than stated) moves the headings far from where they were
        # linearized, and Gauss-Newton steps taken at the stale point for nine more updates made the estimate run
        # away (the tiles preset at 1.5 times the stated noise, the detections one frame late: poses 10^9 m out in a
        # world 50 m across). Powell's dog leg kept it in the world too, at the price of the whole graph's error and
        # gradient after every update (np-graph on the tiles preset at K = 10: 30 s against 21 s; docs/benchmarks.md).
        params.relinearizeSkip = 1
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

    def solved_positions(self, n: int) -> np.ndarray:
        """(n, 2) x, y of the poses 0..n-1 of ISAM2's current estimate (one read of the whole estimate, every pose of
        it in key order X(0), X(1), ... in one call; no matrices built)."""
        est = self.isam.calculateEstimate()
        if self.planar:
            return np.array(gtsam.utilities.extractPose2(est)[:n, :2])
        return np.array(gtsam.utilities.extractPose3(est)[:n, 9:11])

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

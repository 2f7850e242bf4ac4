"""Each object's marginal position covariance from a solved graph: gtsam's marginals where the graph is
small (`object_covariances`), and for a long chain of poses the block-tridiagonal inverse with the
objects' Schur complement (`chain_object_covariances`, `chain_pose_covariances`)."""

from __future__ import annotations

import numpy as np

from npslam_cli.core.geometry import rotate_covariances, to_matrices
from npslam_cli.core.graph import PoseGraph
from npslam_cli.core.optimize.problem import GraphNoise, Problem
from npslam_cli.errors import MethodError
from npslam_cli.timing import timed


def solved_object_covariances(p: Problem, poses: np.ndarray, rows: np.ndarray, n_objects: int,
                              noise: GraphNoise = GraphNoise()) -> np.ndarray | None:
    """(K, d, d) object marginals from the last `solve`'s graph (its cached gtsam.Marginals), when the map is
    that solve's: the same poses, the same noise and the same measurements grouped the same way (`rows`:
    measurement -> object row 0..K-1, -1 = not in the graph); None otherwise (another method's solve, objects
    pruned or added after it: its graph is not the final association's)."""
    sol = p.last_solution
    if sol is None or sol.assign is None or sol.noise != noise or sol.poses.shape != poses.shape \
            or not np.array_equal(sol.poses, poses):
        return None
    on = rows >= 0
    if len(sol.assign) != len(rows) or not np.array_equal(on, sol.assign >= 0):
        return None
    pairs = np.unique(np.stack([rows[on], sol.assign[on]]), axis=1)  # columns sorted by row
    if pairs.shape[1] != n_objects or len(np.unique(pairs[1])) != n_objects or not np.array_equal(pairs[0], np.arange(n_objects)):
        return None  # another partition (or an object with no measurement in the graph)
    ids = [int(k) for k in pairs[1]]
    _, cov = sol.graph.marginal_covariances([], ids)
    return np.stack([np.asarray(cov[k]) for k in ids]) if ids else np.zeros((0, p.dim, p.dim))


@timed("marginals")
def object_covariances(p: Problem, poses: np.ndarray, rows: np.ndarray, locations: np.ndarray,
                       noise: GraphNoise = GraphNoise()) -> np.ndarray:
    """(K, d, d) marginal covariance of each object's position in the map frame, from the factor graph of the
    association `rows` (measurement -> object row 0..K-1, -1 = left out) linearised at `poses` and
    `locations` (K, 3): the prior on x_0, the odometry and the measurements, with the noise of the method's
    solve (`noise`: the problem's sigmas or the method's, and its robust kernel, reweighted at this estimate
    as gtsam linearises it); one gtsam.Marginals for the whole graph. Every object of `rows` is in it, with
    all its measurements, whether or not the method's last solve had it.

    An object seen once is a leaf of that graph: it adds nothing to the poses, so it is left out of the
    factorisation and gets its pose's marginal carried through its measurement, J S_x J^T + R C R^T (exact
    at a solution, where a leaf's residual is zero and a robust kernel's weight is 1). When every object is a
    leaf (fbf-init, ol) what is left is the odometry chain, whose pose marginals are propagated step by step
    (`chain_pose_covariances`)."""
    K, d = len(locations), p.dim
    on = rows >= 0
    n = np.bincount(rows[on], minlength=K)
    if K and (n == 0).any():
        raise MethodError(f"object {int(np.flatnonzero(n == 0)[0])} has no measurement in the graph: it has no marginal covariance")
    single = on & (n[np.maximum(rows, 0)] == 1)
    multi = np.flatnonzero(n > 1)
    leaves = np.flatnonzero(single)
    frames = p.frame_index[leaves]
    own_odom = noise.odom_sigma_xy is None and noise.odom_sigma_theta is None
    sig_xy = p.sigma_xy if noise.odom_sigma_xy is None else noise.odom_sigma_xy
    sig_th = p.sigma_theta if noise.odom_sigma_theta is None else noise.odom_sigma_theta
    meas_cov = _factor_covariances(p, noise)
    out = np.zeros((K, d, d))
    if len(multi):
        g = PoseGraph(p.planar)
        g.rows_of = lambda k: np.flatnonzero(rows == k)
        for t, row in enumerate(poses):
            g.add_pose(t, row)
        g.add_prior(0, p.odometry[0], p.prior_sigma)
        for t in range(1, len(poses)):
            g.add_odometry(t - 1, t, p.odometry[t - 1], p.odometry[t], sig_xy, sig_th, p.odometry_step(t) if own_odom else None)
        for k in multi.tolist():
            g.add_object(k, locations[k])
        for i in np.flatnonzero(on & ~single).tolist():
            g.add_measurement(int(p.frame_index[i]), int(rows[i]), p.offset[i], meas_cov[i], noise.robust, noise.robust_k,
                              p.measurement_model(i) if noise.meas_sigma is None else None)
        pose_cov, obj_cov = g.marginal_covariances(np.unique(frames).tolist(), multi.tolist())
        for k in multi.tolist():
            out[k] = obj_cov[k]
        Sx = np.stack([pose_cov[int(f)] for f in frames]) if len(leaves) else None
    elif len(leaves):
        Sx = chain_pose_covariances(poses, p.planar, p.prior_sigma, sig_xy, sig_th)[frames]
    if len(leaves):
        T = to_matrices(poses)[frames]
        R, o = T[:, :3, :3], p.offset[leaves]
        # d(t + R o) over the pose's tangent: Pose2 (x, y, theta) R [I | (-o_y, o_x)]; Pose3 (omega, v) [-R [o]x | R]
        J = R[:, :2, :2] @ _pose2_jacobian(o) if p.planar else np.concatenate([-R @ _skew(o), R], axis=2)
        world = rotate_covariances(T, np.asarray(meas_cov)[leaves])[:, :d, :d]
        out[rows[leaves]] = world + J @ Sx @ np.transpose(J, (0, 2, 1))
    return out


def chain_object_covariances(p: Problem, poses: np.ndarray, rows: np.ndarray, n_objects: int,
                             noise: GraphNoise = GraphNoise()) -> np.ndarray:
    """(K, d, d) each object's covariance from the odometry chain alone: every measurement is a leaf of the
    dead-reckoning graph (`chain_pose_covariances` carried through it, as for fbf-init), and an object's
    measurements are fused as independent (information added). No loop closure narrows it, and the fusion
    ignores that the measurements share the chain: an approximation, for where gtsam cannot factor the final
    graph (an object the solve collapsed onto its pose, at range 0, makes the system indeterminate)."""
    d = p.dim
    on = np.flatnonzero(rows >= 0)
    sig_xy = p.sigma_xy if noise.odom_sigma_xy is None else noise.odom_sigma_xy
    sig_th = p.sigma_theta if noise.odom_sigma_theta is None else noise.odom_sigma_theta
    meas_cov = _factor_covariances(p, noise)
    frames = p.frame_index[on]
    Sx = chain_pose_covariances(poses, p.planar, p.prior_sigma, sig_xy, sig_th)[frames]
    T = to_matrices(poses)[frames]
    R, o = T[:, :3, :3], p.offset[on]
    J = R[:, :2, :2] @ _pose2_jacobian(o) if p.planar else np.concatenate([-R @ _skew(o), R], axis=2)
    each = rotate_covariances(T, np.asarray(meas_cov)[on])[:, :d, :d] + J @ Sx @ np.transpose(J, (0, 2, 1))
    info = np.zeros((n_objects, d, d))
    np.add.at(info, rows[on], np.linalg.inv(each))
    return np.linalg.inv(info)


def _factor_covariances(p: Problem, noise: GraphNoise) -> np.ndarray:
    """The covariance of every measurement factor of a graph built with `noise`."""
    if noise.meas_sigma is not None:
        return np.broadcast_to(np.eye(3) * noise.meas_sigma**2, p.cov.shape)
    return p.factor_covs


def chain_pose_covariances(poses: np.ndarray, planar: bool, prior_sigma: float, sigma_xy: float,
                           sigma_theta: float) -> np.ndarray:
    """(T, D, D) marginal covariance of every pose (gtsam's tangent: Pose2 x, y, theta; Pose3 omega, v) of a
    graph that is only the prior on x_0 and the odometry between-factors, linearised at `poses` with zero
    odometry residuals (dead reckoning): S_t = Ad(r_t^-1) S_(t-1) Ad(r_t^-1)^T + Q, r_t = x_(t-1)^-1 x_t. What
    gtsam.Marginals gives on that graph (tested), without a factorisation and a call per pose."""
    T = to_matrices(poses)
    inv = np.linalg.inv(T[1:]) @ T[:-1]  # r_t^-1
    if planar:
        D = 3
        A = np.zeros((len(inv), 3, 3))
        A[:, :2, :2] = inv[:, :2, :2]
        A[:, 0, 2], A[:, 1, 2], A[:, 2, 2] = inv[:, 1, 3], -inv[:, 0, 3], 1.0
        Q = np.diag([sigma_xy**2, sigma_xy**2, sigma_theta**2])
    else:
        D = 6
        A = np.zeros((len(inv), 6, 6))
        A[:, :3, :3] = A[:, 3:, 3:] = inv[:, :3, :3]
        A[:, 3:, :3] = _skew(inv[:, :3, 3]) @ inv[:, :3, :3]
        Q = np.diag([sigma_theta**2] * 3 + [sigma_xy**2] * 3)
    S = np.empty((len(T), D, D))
    S[0] = np.eye(D) * prior_sigma**2
    for t in range(1, len(T)):
        S[t] = A[t - 1] @ S[t - 1] @ A[t - 1].T + Q
    return S


def _pose2_jacobian(o: np.ndarray) -> np.ndarray:
    """(N, 2, 3) [I | (-o_y, o_x)] for sensor-frame offsets o (the rotation is applied by the caller)."""
    J = np.zeros((len(o), 2, 3))
    J[:, 0, 0] = J[:, 1, 1] = 1.0
    J[:, 0, 2], J[:, 1, 2] = -o[:, 1], o[:, 0]
    return J


def _skew(o: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices [o]x."""
    S = np.zeros((len(o), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -o[:, 2], o[:, 1], -o[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = o[:, 2], -o[:, 1], o[:, 0]
    return S

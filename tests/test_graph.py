"""graph.py: the gtsam wrapper. Bearing-range noise against a numeric Jacobian, a two-pose one-object solve
with a known answer, and its marginals against the information matrix built by hand."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from npslam_cli.core.geometry import planar
from npslam_cli.core.graph import PoseGraph

SIGMA_M = 0.1  # measurement noise, isotropic (m)
SIGMA_XY, SIGMA_TH = 0.05, 0.02  # odometry noise per step
PRIOR = 1e-3


def _numeric_jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(len(x)):
        e = np.zeros_like(x)
        e[k] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.column_stack(cols)


def _spd(d: int, rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(0.0, 0.1, (d, d))
    return a @ a.T + 0.01 * np.eye(d)


@pytest.mark.parametrize("offset", [[2.0, 1.0], [-0.5, 3.0], [0.3, -0.2]])
def test_planar_bearing_range_noise_is_first_order(offset):
    """Planar: the bearing/range covariance is J C J^T with J the numeric Jacobian of (atan2(y, x), |o|)."""
    o = np.array(offset)
    C = _spd(3, np.random.default_rng(0))
    bearing, r, noise = PoseGraph(True).bearing_range(o, C)
    J = _numeric_jacobian(lambda v: np.array([np.arctan2(v[1], v[0]), np.hypot(v[0], v[1])]), o)
    np.testing.assert_allclose(noise.covariance(), J @ C[:2, :2] @ J.T, rtol=1e-6, atol=1e-10)
    assert bearing.theta() == pytest.approx(np.arctan2(o[1], o[0])) and r == pytest.approx(np.hypot(*o))


@pytest.mark.parametrize("offset", [[2.0, 1.0, 0.5], [0.1, -0.4, 1.5], [-1.0, 0.2, -0.3]])
def test_3d_bearing_range_noise_is_first_order(offset):
    """3D: the covariance of (Unit3 local coordinates, range) is J C J^T with J numeric, through gtsam's own
    Unit3.localCoordinates (the tangent the factor's error lives in)."""
    o = np.array(offset)
    C = _spd(3, np.random.default_rng(1))
    u, r, noise = PoseGraph(False).bearing_range(o, C)

    def f(v: np.ndarray) -> np.ndarray:
        return np.concatenate([u.localCoordinates(gtsam.Unit3(gtsam.Point3(*v))), [np.linalg.norm(v)]])

    J = _numeric_jacobian(f, o)
    np.testing.assert_allclose(noise.covariance(), J @ C @ J.T, rtol=1e-5, atol=1e-10)
    assert r == pytest.approx(np.linalg.norm(o))


def _row(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return planar(np.array([x]), np.array([y]), np.array([yaw]))[0]


def _two_pose_graph(planar_graph: bool) -> PoseGraph:
    """x0 at the origin (prior), odometry says x1 is 1.0 m ahead, x0 sees the object 2.0 m ahead and x1 sees
    it 0.8 m ahead: the three disagree by 0.2 m along x. Started off the answer on purpose."""
    g = PoseGraph(planar_graph)
    d = 2 if planar_graph else 3
    g.add_pose(0, _row(0.0))
    g.add_pose(1, _row(1.3, 0.1, 0.05))
    g.add_object(0, np.array([2.5, 0.3, 0.1])[:d])
    g.add_prior(0, _row(0.0), PRIOR)
    g.add_odometry(0, 1, _row(0.0), _row(1.0), SIGMA_XY, SIGMA_TH)
    C = SIGMA_M**2 * np.eye(3)
    g.add_measurement(0, 0, np.array([2.0, 0.0, 0.0]), C)
    g.add_measurement(1, 0, np.array([0.8, 0.0, 0.0]), C)
    return g


def _along_x_by_hand() -> tuple[np.ndarray, np.ndarray]:
    """Along x the problem is linear (everything lies on the x axis, bearings 0): unknowns (x0, x1, l), rows
    prior x0 = 0, odometry x1 - x0 = 1.0, ranges l - x0 = 2.0 and l - x1 = 0.8. Weighted least squares gives
    the MAP and the inverse information the marginals."""
    A = np.array([[1.0, 0, 0], [-1, 1, 0], [-1, 0, 1], [0, -1, 1]])
    b = np.array([0.0, 1.0, 2.0, 0.8])
    W = np.diag(1.0 / np.array([PRIOR, SIGMA_XY, SIGMA_M, SIGMA_M]) ** 2)
    info = A.T @ W @ A
    return np.linalg.solve(info, A.T @ W @ b), np.linalg.inv(info)


@pytest.mark.parametrize("planar_graph", [True, False])
def test_two_pose_one_object_known_answer(planar_graph):
    """LM reaches the weighted least-squares answer (odometry weighs 4 x a range: x1 = 1 + 0.2/9, l = 2 - 0.8/9,
    up to the prior's tiny give): x1 and the object on the x axis, no rotation, the graph error by hand."""
    g = _two_pose_graph(planar_graph)
    g.optimize()
    x_hat, _ = _along_x_by_hand()
    assert x_hat[1] == pytest.approx(1 + 0.2 / 9, abs=1e-4) and x_hat[2] == pytest.approx(2 - 0.8 / 9, abs=1e-4)
    poses, objs = g.poses(), g.objects()
    np.testing.assert_allclose(poses[:, 0], x_hat[:2], atol=1e-6)
    np.testing.assert_allclose(poses[:, 1:3], 0.0, atol=1e-6)
    np.testing.assert_allclose(poses[:, 3:], [[0, 0, 0, 1]] * 2, atol=1e-6)  # no rotation
    np.testing.assert_allclose(objs[0], [x_hat[2], 0.0, 0.0], atol=1e-6)
    r = np.array([x_hat[0], x_hat[1] - x_hat[0] - 1.0, x_hat[2] - x_hat[0] - 2.0, x_hat[2] - x_hat[1] - 0.8])
    w = 1.0 / np.array([PRIOR, SIGMA_XY, SIGMA_M, SIGMA_M]) ** 2
    assert g.error() == pytest.approx(0.5 * float(r @ (w * r)), rel=1e-5)


@pytest.mark.parametrize("planar_graph", [True, False])
def test_marginals_match_the_information_by_hand(planar_graph):
    """The object's marginal variance along x, and x1's, are the inverse information of the linear problem
    (along x nothing couples to y or the headings here); the relative covariance of an object with itself
    is zero."""
    g = _two_pose_graph(planar_graph)
    g.optimize()
    _, cov = _along_x_by_hand()
    pose_cov, obj_cov = g.marginal_covariances([1], [0])
    assert obj_cov[0][0, 0] == pytest.approx(cov[2, 2], rel=1e-4)
    x_index = 0 if planar_graph else 3  # Pose2 tangent: x y theta; Pose3: rotation first, then translation
    assert pose_cov[1][x_index, x_index] == pytest.approx(cov[1, 1], rel=1e-4)
    np.testing.assert_allclose(g.relative_object_covariance(0, 0), 0.0, atol=1e-12)

"""The published rules (mu2016) as a plain gtsam script: the yardstick `make bench` times `npslam optimize` against.

What a researcher would write without npslam, on a planar npslam measurement log folder: read the two
tables, dead-reckon, then `ROUNDS` rounds of the authors' backward DP sweep (score exp(-4 d^2) * count of the
label, join the best above DP_ALPHA, else a new object) and one batch Levenberg-Marquardt solve (prior on x_0,
odometry with information 10, a measurement factor with information 2 per axis for every detection of an
object with more than FP_THRE detections), and write the objects as a CSV. No checks, no provenance, no
marginals, no viewer files: the least the method costs in a process.

    python benchmarks/mu2016_plain.py LOG_FOLDER OUT.csv
"""

from __future__ import annotations

import json
import sys

import gtsam
import numpy as np
import pandas as pd

ROUNDS, DP_ALPHA, FP_THRE = 5, 0.9, 0
ODOM_SIGMA, MEAS_SIGMA, PRIOR_SIGMA = 1.0 / np.sqrt(10.0), 1.0 / np.sqrt(2.0), 1e-3
X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L


def yaw(q: np.ndarray) -> np.ndarray:
    qx, qy, qz, qw = q.T
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def world(poses: np.ndarray, frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    x, y, th = poses[frame].T
    c, s = np.cos(th), np.sin(th)
    return np.column_stack([x + c * xy[:, 0] - s * xy[:, 1], y + s * xy[:, 0] + c * xy[:, 1]])


def sweep(assign: np.ndarray, pos: np.ndarray, counts: np.ndarray, n: int, w: np.ndarray, lab: np.ndarray) -> int:
    """One backward pass; pos and counts have room for every detection; returns the number of objects."""
    for k in range(len(assign) - 1, -1, -1):
        counts[assign[k], lab[k]] -= 1
        s = np.exp(-4.0 * ((pos[:n] - w[k]) ** 2).sum(axis=1)) * counts[:n, lab[k]]
        j = int(np.argmax(s))
        if s[j] <= DP_ALPHA:
            j, n = n, n + 1
            pos[j] = w[k]
        counts[j, lab[k]] += 1
        assign[k] = j
    return n


def solve(odom: np.ndarray, poses: np.ndarray, frame: np.ndarray, xy: np.ndarray, assign: np.ndarray,
          in_graph: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, gtsam.Values]:
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t, (x, y, th) in enumerate(poses):
        v.insert(X(t), gtsam.Pose2(x, y, th))
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*odom[0]), gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)))
    on = gtsam.noiseModel.Isotropic.Sigma(3, ODOM_SIGMA)
    for t in range(1, len(odom)):
        g.add(gtsam.BetweenFactorPose2(X(t - 1), X(t), gtsam.Pose2(*odom[t - 1]).between(gtsam.Pose2(*odom[t])), on))
    for k in in_graph:
        v.insert(L(int(k)), gtsam.Point2(*w[assign == k].mean(axis=0)))
    member = np.isin(assign, in_graph)
    for i in np.flatnonzero(member):
        ox, oy = xy[i]
        r = max(float(np.hypot(ox, oy)), 1e-6)
        J = np.array([[-oy / r**2, ox / r**2], [ox / r, oy / r]])  # Cartesian noise into bearing and range
        noise = gtsam.noiseModel.Gaussian.Covariance(J @ J.T * MEAS_SIGMA**2 + np.eye(2) * 1e-12)
        g.add(gtsam.BearingRangeFactor2D(X(int(frame[i])), L(int(assign[i])), gtsam.Rot2.fromAngle(np.arctan2(oy, ox)), r, noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-7)
    params.setAbsoluteErrorTol(1e-9)
    est = gtsam.LevenbergMarquardtOptimizer(g, v, params).optimize()
    return gtsam.utilities.extractPose2(est), est


def main(folder: str, out: str) -> None:
    m = pd.read_parquet(f"{folder}/measurements.parquet").sort_values("det")
    o = pd.read_parquet(f"{folder}/odometry.parquet").sort_values("frame")
    odom = np.column_stack([o["x"], o["y"], yaw(o[["qx", "qy", "qz", "qw"]].to_numpy())])
    row = pd.Series(np.arange(len(o)), index=o["frame"].to_numpy())
    frame = row.loc[m["frame"].to_numpy()].to_numpy()
    xy = m[["x", "y"]].to_numpy(dtype=float)
    with open(f"{folder}/dataset.json") as f:
        classes = json.load(f)["classes"]
    lab = m["label"].map({c: n for n, c in enumerate(classes)}).to_numpy()
    poses = odom.copy()
    w = world(poses, frame, xy)
    assign = np.arange(len(m))
    pos = np.zeros((2 * len(m), 2))
    counts = np.zeros((2 * len(m), len(classes)), dtype=np.int64)
    pos[: len(m)], n = w, len(m)
    counts[assign, lab] = 1
    for _ in range(ROUNDS):
        w = world(poses, frame, xy)
        if n + len(m) > len(pos):  # room for every detection to start a new object in this sweep
            pos, counts = np.concatenate([pos, np.zeros_like(pos)]), np.concatenate([counts, np.zeros_like(counts)])
        n = sweep(assign, pos, counts, n, w, lab)
        in_graph = np.flatnonzero(np.bincount(assign, minlength=n) > FP_THRE)
        poses, est = solve(odom, poses, frame, xy, assign, in_graph, w)
        for k in in_graph:
            pos[k] = np.asarray(est.atPoint2(L(int(k))))
    rows = [(int(k), classes[int(np.argmax(counts[k]))], *pos[k]) for k in in_graph]
    pd.DataFrame(rows, columns=["object", "label", "x", "y"]).to_csv(out, index=False)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])

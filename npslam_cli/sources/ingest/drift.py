"""A drifting copy of a true trajectory, for testing what object loop closures can undo.

Every relative motion of the true trajectory T_{k-1}^-1 T_k is followed by a small random error: a
rotation about the world's vertical axis (heading, the error that grows fastest in visual odometry) and
a translation, each drawn once from a standard normal with `seed` (numpy's default_rng) and scaled
together by one factor, found by bisection, so that the last pose ends `end_drift` m from the truth.
The errors of yaw and translation per step are in the ratio `yaw_per_meter` rad : 1 m.

`python -m npslam_cli.sources.ingest.drift GROUND_TRUTH.tum OUT.tum [--end-drift 0.3] [--seed 0]`
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import POSE_COLUMNS, compose_chain, from_matrices, relative, to_matrices


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _chain(T: np.ndarray, yaw: np.ndarray, trans: np.ndarray, scale: float) -> np.ndarray:
    steps = relative(T).copy()
    for k in range(len(steps)):
        E = np.eye(4)
        E[:3, :3] = _rot_z(scale * yaw[k])
        E[:3, 3] = scale * trans[k]
        # the error in the world's orientation: R_k^T E_R R_k turns heading about the vertical
        R = T[k + 1, :3, :3]
        E_local = np.eye(4)
        E_local[:3, :3] = R.T @ E[:3, :3] @ R
        E_local[:3, 3] = R.T @ E[:3, 3]
        steps[k] = steps[k] @ E_local
    return compose_chain(T[0], steps)


def drifted(gt: pd.DataFrame, end_drift: float = 0.3, seed: int = 0, yaw_per_meter: float = 0.5) -> pd.DataFrame:
    """The trajectory `gt` (pose rows) with accumulated random odometry error, `end_drift` m off at the end."""
    T = to_matrices(gt[POSE_COLUMNS].to_numpy(dtype=float))
    rng = np.random.default_rng(seed)
    n = len(T) - 1
    yaw = rng.standard_normal(n) * yaw_per_meter
    trans = rng.standard_normal((n, 3))
    trans[:, 2] *= 0.3  # height drifts less (gravity is observed)

    def end(scale: float) -> float:
        return float(np.linalg.norm(_chain(T, yaw, trans, scale)[-1, :3, 3] - T[-1, :3, 3]))

    lo, hi = 0.0, 1e-3
    while end(hi) < end_drift and hi < 1.0:
        hi *= 2
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if end(mid) < end_drift else (lo, mid)
    out = gt.copy()
    out[POSE_COLUMNS] = from_matrices(_chain(T, yaw, trans, 0.5 * (lo + hi)))
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    from npslam_cli.errors import InputError
    from npslam_cli.io.artifacts import read_tum, write_tum

    ap = argparse.ArgumentParser(prog="python -m npslam_cli.sources.ingest.drift", description=__doc__.split("\n")[0])
    ap.add_argument("groundtruth", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--end-drift", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        gt = read_tum(a.groundtruth)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    d = drifted(gt, a.end_drift, a.seed)
    write_tum(d, a.out)
    err = np.linalg.norm(d[["x", "y", "z"]].to_numpy() - gt[["x", "y", "z"]].to_numpy(), axis=1)
    print(f"{a.out}: {len(d)} poses, {err[-1]:.3f} m off at the end (max {err.max():.3f} m), seed {a.seed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

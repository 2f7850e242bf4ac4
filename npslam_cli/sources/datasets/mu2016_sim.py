"""The Mu et al. (IROS 2016) authors' simulated scene (`simulation.mat`) as a measurement log.

15 objects of 5 classes in a plane, 766 odometry steps, 1098 detections; the authors add noise
when they run (`main_simulation.m`), so does `load(path, seed)`: N(0, `meas_sigma`) per axis on
the detections, N(0, `odom_sigma_xy`) on each odometry `dpos` component, N(0, `odom_sigma_theta`)
on `dtheta` (0.1 m, 0.02 m, 0.01 rad by default), drawn in that order from `default_rng(seed)`.

What the file holds, checked against `truth_traj` / `truth_objects` (tests/test_datasets.py;
this differs from the data folder's README in three places):

* The file already holds one noise draw: its steps differ from the true relative motions by
  ~0.01 m per axis and ~0.01 rad (RMS), its detections from the true relative positions by
  ~0.1 m per axis, Gaussian. So the log's noise (dataset.json) is the file's plus the added noise.
* Headings: `truth_traj` theta is the direction of travel, but `dpos` (steps and detections) is
  expressed in a frame at yaw = -theta (the authors' generator rotates by R' where it means R),
  so the log's robot frame has yaw = -theta, as the README says. A step turns first, then
  translates in the new heading: pose_{k+1} = pose_k * (Rot(-dtheta) dpos, -dtheta).
* Frames: frame 0 is the start (origin, heading 0 in the odometry), frame i >= 1 is after step i
  and is `truth_traj` row i (1-based); true frame 0 is row 1 with the file's first step undone.
  A detection with `id1` = j was generated at `truth_traj` row j + 1 (1-based), i.e. frame j + 1:
  the authors' code attaches it to frame j, one step early (0.1 m along the path).

Scores: the file has none, every detection scores 1.0; its label (1-5) is the object's class + 1.
Class names are the first five of `npslam_cli.sources.scenes.CLASS_NAMES`. Stamps are frame * 0.1 s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import planar
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog, validate_table
from npslam_cli.sources.scenes import CLASS_NAMES

FILE = "simulation.mat"
VARIABLES = ("node_edge", "lm_edge", "truth_traj", "truth_objects")
CLASSES = CLASS_NAMES[:5]
DT = 0.1
FILE_NOISE = {"odom_sigma_xy": 0.01, "odom_sigma_theta": 0.01, "meas_sigma": 0.1}  # measured, see above
ADDED_NOISE = {"odom_sigma_xy": 0.02, "odom_sigma_theta": 0.01, "meas_sigma": 0.1}  # main_simulation.m


def _file(path: Path) -> Path:
    path = Path(path)
    return path / FILE if path.is_dir() else path


def _rot(yaw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate row vectors `v` (N, 2) by angles `yaw` (N,)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]])


def read_simulation(path: Path) -> dict[str, np.ndarray]:
    """The file's arrays, checked: steps (N, 2), dtheta (N,), det_frame/det_object (0-based), det_xy,
    det_label (1-5), truth (N, 3) x y theta, objects (M, 3) x y class."""
    from npslam_cli.sources.datasets import read_mat

    f = _file(path)
    if not f.is_file():
        raise InputError(f, "file not found")
    mat = read_mat(f)
    missing = [v for v in VARIABLES if v not in mat]
    if missing:
        raise InputError(f, f"no variable(s) {', '.join(missing)} (not the authors' simulation)")
    ne, le = mat["node_edge"], mat["lm_edge"]
    out = {
        "steps": np.asarray(ne.dpos, dtype=float).reshape(2, -1).T,
        "dtheta": np.asarray(ne.dtheta, dtype=float).ravel(),
        "det_frame": np.asarray(le.id1, dtype=np.int64).ravel() + 1,
        "det_object": np.asarray(le.id2, dtype=np.int64).ravel() - 1,
        "det_xy": np.asarray(le.dpos, dtype=float).reshape(2, -1).T,
        "det_label": np.asarray(le.label, dtype=np.int64).ravel(),
        "truth": np.asarray(mat["truth_traj"], dtype=float).reshape(-1, 3),
        "objects": np.asarray(mat["truth_objects"], dtype=float).reshape(-1, 3),
    }
    n, m = len(out["dtheta"]), len(out["objects"])
    if len(out["steps"]) != n or len(out["truth"]) != n:
        raise InputError(f, f"node_edge has {len(out['steps'])} dpos and {n} dtheta, truth_traj {len(out['truth'])} rows")
    if not all(len(out[k]) == len(out["det_frame"]) for k in ("det_object", "det_xy", "det_label")):
        raise InputError(f, "lm_edge fields differ in length")
    if out["det_frame"].size and (out["det_frame"].min() < 1 or out["det_frame"].max() > n):
        raise InputError(f, f"lm_edge.id1 outside 0..{n - 1}")
    if out["det_object"].size and (out["det_object"].min() < 0 or out["det_object"].max() >= m):
        raise InputError(f, f"lm_edge.id2 outside 1..{m}")
    if not set(np.unique(out["det_label"])) <= set(range(1, len(CLASSES) + 1)):
        raise InputError(f, f"lm_edge.label outside 1..{len(CLASSES)}")
    return out


def true_poses(sim: dict[str, np.ndarray]) -> np.ndarray:
    """True (x, y, yaw) of frames 0..N: frame i >= 1 is truth_traj row i at yaw = -theta, frame 0 is
    frame 1 with the file's first step undone."""
    t = sim["truth"]
    yaw1 = -t[0, 2]
    p0 = t[0, :2] - _rot(np.array([yaw1]), sim["steps"][:1])[0]
    first = np.array([[p0[0], p0[1], yaw1 + sim["dtheta"][0]]])
    return np.vstack([first, np.column_stack([t[:, :2], -t[:, 2]])])


def compose(steps: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
    """Dead reckoning from the origin: yaw_{k+1} = yaw_k - dtheta_k, p_{k+1} = p_k + Rot(yaw_{k+1}) dpos_k."""
    yaw = np.concatenate([[0.0], -np.cumsum(dtheta)])
    xy = np.vstack([np.zeros((1, 2)), np.cumsum(_rot(yaw[1:], steps), axis=0)])
    return np.column_stack([xy, yaw])


def load_mu2016(path: Path, seed: int = 0, noise: bool = True, odom_sigma_xy: float = ADDED_NOISE["odom_sigma_xy"],
                odom_sigma_theta: float = ADDED_NOISE["odom_sigma_theta"],
                meas_sigma: float = ADDED_NOISE["meas_sigma"]) -> MeasurementLog:
    """The authors' simulation with noise drawn from `seed` (none when `noise` is False: the file as is)."""
    f = _file(path)
    sim = read_simulation(f)
    det_xy, steps, dtheta = sim["det_xy"], sim["steps"], sim["dtheta"]
    added = {"odom_sigma_xy": odom_sigma_xy, "odom_sigma_theta": odom_sigma_theta, "meas_sigma": meas_sigma}
    if noise:
        rng = np.random.default_rng(seed)
        det_xy = det_xy + rng.normal(0.0, 1.0, det_xy.shape) * meas_sigma
        steps = steps + rng.normal(0.0, 1.0, steps.shape) * odom_sigma_xy
        dtheta = dtheta + rng.normal(0.0, 1.0, dtheta.shape) * odom_sigma_theta
    else:
        added = dict.fromkeys(added, 0.0)
    frames = np.arange(len(dtheta) + 1, dtype=np.int64)
    n_det = len(det_xy)
    meas = pd.DataFrame({
        "det": np.arange(n_det, dtype=np.int64), "frame": sim["det_frame"], "stamp": sim["det_frame"] * DT,
        "label": [CLASSES[k - 1] for k in sim["det_label"]], "score": np.ones(n_det),
        "x": det_xy[:, 0], "y": det_xy[:, 1], "z": np.zeros(n_det), "gt_object": sim["det_object"],
    })

    def pose_table(p: np.ndarray) -> pd.DataFrame:
        df = pd.DataFrame(planar(p[:, 0], p[:, 1], p[:, 2]), columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
        df.insert(0, "stamp", frames * DT)
        df.insert(0, "frame", frames)
        return df

    obj = sim["objects"]
    gt_objects = pd.DataFrame({"object": np.arange(len(obj), dtype=np.int64),
                               "label": [CLASSES[int(c)] for c in obj[:, 2]],
                               "x": obj[:, 0], "y": obj[:, 1], "z": np.zeros(len(obj))})
    how = f"noise seed {seed}" if noise else "no added noise"
    dataset: dict[str, Any] = {
        "planar": True,
        "classes": list(CLASSES),
        # the generator keeps objects closer than FOV whose bearing from the direction of travel is below AOV
        "sensor": {"max_range": 4.0, "fov_deg": 120.0},
        "noise": {k: float(np.hypot(FILE_NOISE[k], added[k])) for k in FILE_NOISE},
        "source": f"Mu et al. 2016 simulation ({f.name}), {how}",
        "frame_id": "base_link",
    }
    return MeasurementLog(validate_table(meas, "measurements", f), validate_table(pose_table(compose(steps, dtheta)), "odometry", f),
                          dataset, pose_table(true_poses(sim)), gt_objects, source=f)


class Mu2016Simulation:
    """Dataloader for the authors' `simulation.mat` (a file, or a folder holding it)."""

    name = "mu2016-sim"

    def detect(self, path: Path) -> bool:
        f = _file(Path(path))
        if not (f.is_file() and f.suffix == ".mat"):
            return False
        from npslam_cli.sources.datasets import mat_variables

        return set(VARIABLES) <= mat_variables(f)

    def load(self, path: Path, seed: int = 0, noise: bool = True) -> MeasurementLog:
        return load_mu2016(Path(path), seed=seed, noise=noise)

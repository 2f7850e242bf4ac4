"""The paper's simulation: objects on a plane, a robot that passes through them several times,
noisy odometry, range- and field-of-view-limited noisy position measurements, and (preset
`hard`) confused labels and low-score false positives."""

from __future__ import annotations

import numpy as np
import pandas as pd

from npslam_cli.artifacts import MeasurementLog
from npslam_cli.config import SimulateConfig
from npslam_cli.geometry import planar

CLASS_NAMES = ["chair", "screen", "keyboard", "cup", "toy_car", "lamp", "plant", "book", "bottle", "bag"]


def place_objects(cfg: SimulateConfig, rng: np.random.Generator) -> pd.DataFrame:
    """Objects uniformly in the square, at least `min_object_separation` apart, round-robin classes."""
    n = cfg.n_classes * cfg.objects_per_class
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0.0, cfg.area, size=2)
        if all(np.linalg.norm(p - q) >= cfg.min_object_separation for q in pts):
            pts.append(p)
    xy = np.array(pts)
    labels = [class_names(cfg)[k % cfg.n_classes] for k in range(n)]
    return pd.DataFrame({"object": np.arange(n, dtype=np.int64), "label": labels,
                         "x": xy[:, 0], "y": xy[:, 1], "z": np.zeros(n)})


def class_names(cfg: SimulateConfig) -> list[str]:
    if cfg.n_classes <= len(CLASS_NAMES):
        return CLASS_NAMES[: cfg.n_classes]
    return [f"class{k}" for k in range(cfg.n_classes)]


def lawnmower_path(cfg: SimulateConfig) -> np.ndarray:
    """True planar poses (x, y, yaw), `step` apart by arc length, along back-and-forth rows.

    Rows run along x at y = 12.5%, 37.5%, 62.5%, 87.5% of the area (up), then 75%, 50%, 25%
    (down, between the first ones), and so on, joined by half circles. Every object is passed
    by several rows from both directions, so the loops close row by row as in the paper.
    """
    a = cfg.area
    pattern = [0.125, 0.375, 0.625, 0.875, 0.75, 0.5, 0.25]
    x0, x1 = 0.15 * a, 0.85 * a
    need = cfg.n_poses * cfg.step + 1.0
    pts: list[np.ndarray] = []
    length, row, heading = 0.0, 0, 1.0
    while length < need:
        y = pattern[row % len(pattern)] * a
        xs = np.linspace(x0, x1, 200) if heading > 0 else np.linspace(x1, x0, 200)
        pts.append(np.column_stack([xs, np.full_like(xs, y)]))
        y_next = pattern[(row + 1) % len(pattern)] * a
        r = (y_next - y) / 2.0
        phi = np.linspace(-np.pi / 2, np.pi / 2, 100)[1:-1]
        cx = xs[-1]
        arc_x = cx + heading * abs(r) * np.cos(phi)
        arc_y = y + r + r * np.sin(phi)
        pts.append(np.column_stack([arc_x, arc_y]))
        length += (x1 - x0) + np.pi * abs(r)
        row, heading = row + 1, -heading
    curve = np.vstack(pts)
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    want = np.arange(cfg.n_poses) * cfg.step
    x = np.interp(want, arc, curve[:, 0])
    y = np.interp(want, arc, curve[:, 1])
    ahead = want + 0.05
    yaw = np.arctan2(np.interp(ahead, arc, curve[:, 1]) - y, np.interp(ahead, arc, curve[:, 0]) - x)
    return np.column_stack([x, y, yaw])


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


def noisy_odometry(truth: np.ndarray, cfg: SimulateConfig, rng: np.random.Generator) -> np.ndarray:
    """Dead-reckoned poses from true relative motions plus Gaussian noise per step."""
    c, s = np.cos(truth[:-1, 2]), np.sin(truth[:-1, 2])
    d = truth[1:, :2] - truth[:-1, :2]
    rel = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                           _wrap(truth[1:, 2] - truth[:-1, 2])])
    rel = rel + rng.normal(0.0, 1.0, rel.shape) * [cfg.odom_sigma_xy, cfg.odom_sigma_xy, cfg.odom_sigma_theta]
    out = np.empty_like(truth)
    out[0] = truth[0]
    for t, (dx, dy, dth) in enumerate(rel, start=1):
        x, y, th = out[t - 1]
        out[t] = [x + np.cos(th) * dx - np.sin(th) * dy, y + np.sin(th) * dx + np.cos(th) * dy, _wrap(np.array(th + dth))]
    return out


def _visible(pose: np.ndarray, pts: np.ndarray, cfg: SimulateConfig) -> tuple[np.ndarray, np.ndarray]:
    x, y, th = pose
    d = pts - [x, y]
    local = np.column_stack([np.cos(th) * d[:, 0] + np.sin(th) * d[:, 1], -np.sin(th) * d[:, 0] + np.cos(th) * d[:, 1]])
    rng_ = np.linalg.norm(local, axis=1)
    bearing = np.arctan2(local[:, 1], local[:, 0])
    vis = (rng_ <= cfg.max_range) & (rng_ > 0.2) & (np.abs(bearing) <= np.radians(cfg.fov_deg) / 2.0)
    return vis, local


def simulate(cfg: SimulateConfig) -> MeasurementLog:
    """The paper's simulation as a measurement log with ground truth; deterministic in `cfg.seed`."""
    rng = np.random.default_rng(cfg.seed)
    objects = place_objects(cfg, rng)
    names = class_names(cfg)
    truth = lawnmower_path(cfg)
    odom = noisy_odometry(truth, cfg, rng)
    hard = cfg.preset == "hard"
    obj_xy = objects[["x", "y"]].to_numpy()
    obj_label = objects["label"].to_numpy()
    # A hard scene also has a few spots that fool the detector again and again (posters, reflections).
    phantoms = rng.uniform(1.0, cfg.area - 1.0, size=(2 if hard else 0, 2))
    rows: list[tuple[int, str, float, float, float, int]] = []
    for t, pose in enumerate(truth):
        vis, local = _visible(pose, obj_xy, cfg)
        for k in np.flatnonzero(vis):
            if rng.random() >= cfg.p_detect:
                continue
            label, score = str(obj_label[k]), float(rng.uniform(0.6, 1.0))
            if hard and rng.random() < cfg.p_confuse:
                label = names[(names.index(label) + int(rng.integers(1, len(names)))) % len(names)]
                score = float(rng.uniform(0.4, 0.8))
            o = local[k] + rng.normal(0.0, cfg.meas_sigma, 2)
            rows.append((t, label, score, float(o[0]), float(o[1]), int(k)))
        if not hard:
            continue
        pvis, plocal = _visible(pose, phantoms, cfg)
        for k in np.flatnonzero(pvis):
            if rng.random() < 0.3:
                o = plocal[k] + rng.normal(0.0, cfg.meas_sigma, 2)
                rows.append((t, names[int(rng.integers(len(names)))], float(rng.uniform(0.05, cfg.fp_score_max)),
                             float(o[0]), float(o[1]), -1))
        for _ in range(rng.poisson(cfg.p_false_positive)):
            r = rng.uniform(0.5, cfg.max_range)
            b = rng.uniform(-1.0, 1.0) * np.radians(cfg.fov_deg) / 2.0
            rows.append((t, names[int(rng.integers(len(names)))], float(rng.uniform(0.05, cfg.fp_score_max)),
                         float(r * np.cos(b)), float(r * np.sin(b)), -1))
    frame = np.array([r[0] for r in rows], dtype=np.int64)
    stamps = np.arange(cfg.n_poses) * (cfg.step / 1.0)  # the robot drives at 1 m/s
    meas = pd.DataFrame({
        "det": np.arange(len(rows), dtype=np.int64),
        "frame": frame,
        "stamp": stamps[frame],
        "label": [r[1] for r in rows],
        "score": np.array([r[2] for r in rows]),
        "x": np.array([r[3] for r in rows]),
        "y": np.array([r[4] for r in rows]),
        "z": np.zeros(len(rows)),
        "gt_object": np.array([r[5] for r in rows], dtype=np.int64),
    })

    def pose_table(p: np.ndarray) -> pd.DataFrame:
        df = pd.DataFrame(planar(p[:, 0], p[:, 1], p[:, 2]), columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
        df.insert(0, "stamp", stamps)
        df.insert(0, "frame", np.arange(cfg.n_poses, dtype=np.int64))
        return df

    dataset = {
        "planar": True,
        "classes": names,
        "sensor": {"max_range": cfg.max_range, "fov_deg": cfg.fov_deg},
        "noise": {"odom_sigma_xy": cfg.odom_sigma_xy, "odom_sigma_theta": cfg.odom_sigma_theta,
                  "meas_sigma": cfg.meas_sigma},
        "source": f"npslam simulate --preset {cfg.preset} --seed {cfg.seed}",
        "frame_id": "base_link",
    }
    return MeasurementLog(meas, pose_table(odom), dataset, pose_table(truth), objects)

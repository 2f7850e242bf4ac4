"""The paper's simulation: objects on a plane, a robot that passes through them several times, noisy odometry,
range- and field-of-view-limited noisy position measurements (or bearings alone: `measurement`), and (preset `hard`)
confused labels and low-score false positives. Also the presets `aliasing` (an office of look-alike objects), `tiles`
(the paper's world repeated) and `mu2016` (the authors' own simulated scene, `sources.datasets.mu2016_sim`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from npslam_cli.config import SimulateConfig
from npslam_cli.core.geometry import from_matrices, planar, to_matrices
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog
from npslam_cli.sources import scenes
from npslam_cli.sources.bearing_views import as_bearings
from npslam_cli.sources.scenes import (  # noqa: F401 (simulate.CLASS_NAMES, ...: the paper's world is scenes')
    CLASS_NAMES,
    MAX_DRAWS_PER_OBJECT,
    class_names,
    lawnmower_path,
    place_objects,
)

Row = tuple[int, str, float, float, float, int]  # frame, label, score, x, y, gt_object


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


def observe(truth: np.ndarray, objects: pd.DataFrame, names: list[str], cfg: SimulateConfig, rng: np.random.Generator,
            confuse: bool = False, clutter: bool = False, phantoms: np.ndarray | None = None) -> list[Row]:
    """Detections from the true poses: each visible object seen with chance `p_detect`, score U(0.6, 1),
    position noise `meas_sigma`; with `confuse`, the label replaced by another class with chance
    `p_confuse` (score U(0.4, 0.8)); with `clutter`, detections of `phantoms` (chance 0.3 each when in
    view) and Poisson(`p_false_positive`) random false positives per frame, scored U(0.05, `fp_score_max`)."""
    obj_xy = objects[["x", "y"]].to_numpy()
    obj_label = objects["label"].to_numpy()
    obj_id = objects["object"].to_numpy()
    rows: list[Row] = []
    for t, pose in enumerate(truth):
        vis, local = _visible(pose, obj_xy, cfg)
        for k in np.flatnonzero(vis):
            if rng.random() >= cfg.p_detect:
                continue
            label, score = str(obj_label[k]), float(rng.uniform(0.6, 1.0))
            if confuse and rng.random() < cfg.p_confuse:
                label = names[(names.index(label) + int(rng.integers(1, len(names)))) % len(names)]
                score = float(rng.uniform(0.4, 0.8))
            o = local[k] + rng.normal(0.0, cfg.meas_sigma, 2)
            rows.append((t, label, score, float(o[0]), float(o[1]), int(obj_id[k])))
        if not clutter:
            continue
        if phantoms is not None and len(phantoms):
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
    return rows


def build_log(cfg: SimulateConfig, truth: np.ndarray, odom: np.ndarray, rows: list[Row], names: list[str],
              objects: pd.DataFrame) -> MeasurementLog:
    """The measurement log of a simulated scene (the robot drives at 1 m/s: stamps are arc length)."""
    n = len(truth)
    frame = np.array([r[0] for r in rows], dtype=np.int64)
    stamps = np.arange(n) * (cfg.step / 1.0)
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
        df.insert(0, "frame", np.arange(n, dtype=np.int64))
        return df

    source = f"npslam simulate --preset {cfg.preset} --seed {cfg.seed}"
    if cfg.preset == "tiles":
        source += f" (simulate.tiles={cfg.tiles})"
    dataset = {
        "planar": True,
        "classes": names,
        "sensor": {"max_range": cfg.max_range, "fov_deg": cfg.fov_deg, "p_detect": cfg.p_detect},
        "noise": {"odom_sigma_xy": cfg.odom_sigma_xy, "odom_sigma_theta": cfg.odom_sigma_theta,
                  "meas_sigma": cfg.meas_sigma},
        "source": source,
        "frame_id": "base_link",
    }
    return MeasurementLog(meas, pose_table(odom), dataset, pose_table(truth), objects)


def simulate_paper(cfg: SimulateConfig) -> MeasurementLog:
    """Presets `paper` and `hard`: the paper's scene (`place_objects`, `lawnmower_path`); `hard` adds
    label confusions, two phantom spots and random low-score false positives."""
    rng = np.random.default_rng(cfg.seed)
    objects = place_objects(cfg, rng)
    names = class_names(cfg)
    truth = lawnmower_path(cfg)
    odom = noisy_odometry(truth, cfg, rng)
    hard = cfg.preset == "hard"
    # A hard scene also has a few spots that fool the detector again and again (posters, reflections).
    phantoms = rng.uniform(1.0, cfg.area - 1.0, size=(2 if hard else 0, 2))
    rows = observe(truth, objects, names, cfg, rng, confuse=hard, clutter=hard, phantoms=phantoms)
    return build_log(cfg, truth, odom, rows, names, objects)


def simulate_aliasing(cfg: SimulateConfig) -> MeasurementLog:
    """Preset `aliasing`: an office of look-alike objects (`scenes.aliasing_objects`: ten chairs in two
    rows and four screens in a row, 1.2 m apart, and a plant, a lamp and a bag), driven around on a
    closed loop (`scenes.office_loop`, `n_poses` poses, three laps by default) whose dead reckoning
    drifts by more than the chairs' spacing. Labels are confused (`p_confuse`), random low-score false
    positives added (`p_false_positive`, `fp_score_max`). Fixed: the layout and route. Used: seed,
    n_poses, step, odom_sigma_*, max_range, fov_deg, meas_sigma, p_detect, p_confuse,
    p_false_positive, fp_score_max (the preset's own defaults in `SimulateConfig.PRESET_DEFAULTS`)."""
    rng = np.random.default_rng(cfg.seed)
    truth = scenes.sample_curve(scenes.office_loop(), cfg.n_poses, cfg.step, closed=True)
    odom = noisy_odometry(truth, cfg, rng)
    objects = scenes.aliasing_objects(rng)
    names = list(scenes.ALIASING_CLASSES)
    rows = observe(truth, objects, names, cfg, rng, confuse=True, clutter=True)
    return build_log(cfg, truth, odom, rows, names, objects)


def simulate_tiles(cfg: SimulateConfig) -> MeasurementLog:
    """Preset `tiles`: `tiles` independent paper scenes side by side on a grid (`scenes.tile_origins`,
    visited row by row as a serpentine; tile k's objects from `place_objects`, ids k * n ... k * n + n - 1),
    one lawnmower over each (`scenes.tiles_path`, about 608 poses per 10 m tile) joined by transits,
    one odometry chain, the paper's detection model. Used: seed, tiles, n_classes,
    objects_per_class, area, min_object_separation, step, odom_sigma_*, max_range, fov_deg,
    meas_sigma, p_detect; not n_poses (the path's length follows from the tiles)."""
    rng = np.random.default_rng(cfg.seed)
    per_tile = [place_objects(cfg, rng) for _ in range(cfg.tiles)]
    n = len(per_tile[0])
    for k, (df, origin) in enumerate(zip(per_tile, scenes.tile_origins(cfg.tiles, cfg.area), strict=True)):
        df["object"] += k * n
        df["x"] += origin[0]
        df["y"] += origin[1]
    objects = pd.concat(per_tile, ignore_index=True)
    truth = scenes.tiles_path(cfg.area, cfg.tiles, cfg.step)
    odom = noisy_odometry(truth, cfg, rng)
    names = class_names(cfg)
    rows = observe(truth, objects, names, cfg, rng)
    return build_log(cfg, truth, odom, rows, names, objects)


def mu2016_source(cfg: SimulateConfig) -> Path:
    """The authors' simulation file: `simulate.source`, else ../shared/data/mu2016_simulation beside
    the current folder or beside the repository."""
    if cfg.source is not None:
        return Path(cfg.source)
    rel = Path("..") / "shared" / "data" / "mu2016_simulation"
    candidates = [Path.cwd() / rel, Path(__file__).resolve().parents[2] / rel]
    for c in candidates:
        if (c / "simulation.mat").is_file():
            return c.resolve()
    raise InputError(candidates[0], "no simulation.mat here nor beside the repository "
                     "(set simulate.source to the mu2016_simulation folder or its simulation.mat)")


def simulate(cfg: SimulateConfig) -> MeasurementLog:
    """The simulation of `cfg.preset` as a measurement log with ground truth; deterministic in `cfg.seed`.

    A log can lie about its noise (`meas_noise_scale`, `odom_noise_scale`: drawn at that multiple of the
    sigmas dataset.json states) and about its clock (`detection_offset`: every detection logged at the
    frame that many frames after the pose it was seen from), so that a method's robustness to a wrong noise
    model is testable on every preset."""
    drawn = cfg.model_copy(update={"meas_sigma": cfg.meas_sigma * cfg.meas_noise_scale,
                                   "odom_sigma_xy": cfg.odom_sigma_xy * cfg.odom_noise_scale,
                                   "odom_sigma_theta": cfg.odom_sigma_theta * cfg.odom_noise_scale})
    if cfg.preset == "aliasing":
        log = simulate_aliasing(drawn)
    elif cfg.preset == "tiles":
        log = simulate_tiles(drawn)
    elif cfg.preset == "mu2016":
        log = _simulate_mu2016(cfg)
    elif cfg.preset == "office3d":
        log = simulate_office3d(drawn.model_copy(update={"meas_sigma": cfg.meas_sigma}))  # the scale is drawn per covariance
    else:
        log = simulate_paper(drawn)
    if cfg.preset != "mu2016":
        log.dataset["noise"] = {"odom_sigma_xy": cfg.odom_sigma_xy, "odom_sigma_theta": cfg.odom_sigma_theta,
                                "meas_sigma": cfg.meas_sigma}
    _describe_lies(log, cfg)
    if cfg.measurement == "bearing":  # a camera without depth (sources.bearing_views)
        log = as_bearings(log, np.radians(cfg.bearing_sigma_deg), np.random.default_rng([cfg.seed, 25]))
    return offset_detections(log, cfg.detection_offset) if cfg.detection_offset else log


def _simulate_mu2016(cfg: SimulateConfig) -> MeasurementLog:
    """The authors' scene; a noise scale s makes the log's whole noise (the file's draw and the added one)
    s times what dataset.json states: added_true = sqrt(s^2 (file^2 + added^2) - file^2)."""
    from npslam_cli.sources.datasets.mu2016_sim import FILE_NOISE, load_mu2016

    stated = {"odom_sigma_xy": cfg.odom_sigma_xy, "odom_sigma_theta": cfg.odom_sigma_theta, "meas_sigma": cfg.meas_sigma}
    scale = {"odom_sigma_xy": cfg.odom_noise_scale, "odom_sigma_theta": cfg.odom_noise_scale, "meas_sigma": cfg.meas_noise_scale}
    drawn = {k: float(np.sqrt(max(scale[k] ** 2 * (FILE_NOISE[k] ** 2 + v**2) - FILE_NOISE[k] ** 2, 0.0)))
             for k, v in stated.items()}
    log = load_mu2016(mu2016_source(cfg), seed=cfg.seed, odom_sigma_xy=drawn["odom_sigma_xy"],
                      odom_sigma_theta=drawn["odom_sigma_theta"], meas_sigma=drawn["meas_sigma"])
    log.dataset["noise"] = {k: float(np.hypot(FILE_NOISE[k], v)) for k, v in stated.items()}
    # what the log really holds: the file's draw cannot be taken out (a scale below 1 stops at the file's noise)
    log.dataset["drawn_noise"] = {k: float(np.hypot(FILE_NOISE[k], v)) for k, v in drawn.items()}
    return log


def _describe_lies(log: MeasurementLog, cfg: SimulateConfig) -> None:
    """dataset.json says what the simulation drew (`drawn_noise`; the solver never reads it) and, in `source`,
    how it lies."""
    lies = {"meas_noise_scale": cfg.meas_noise_scale, "odom_noise_scale": cfg.odom_noise_scale,
            "detection_offset": cfg.detection_offset}
    lies = {k: v for k, v in lies.items() if v != (0 if k == "detection_offset" else 1.0)}
    if lies:
        log.dataset["source"] += " " + " ".join(f"{k}={v}" for k, v in lies.items())
    if "drawn_noise" not in log.dataset:
        log.dataset["drawn_noise"] = {k: float(v) * (cfg.meas_noise_scale if k == "meas_sigma" else cfg.odom_noise_scale)
                                      for k, v in log.dataset["noise"].items()}


def offset_detections(log: MeasurementLog, offset: int) -> MeasurementLog:
    """Every detection logged `offset` frames after the pose it was seen from (those that would fall outside
    the log are dropped, the rest renumbered): the clock offset a detector and an odometry can have."""
    m = log.measurements
    frames = log.odometry["frame"].to_numpy()
    stamps = log.odometry["stamp"].to_numpy()
    row = np.searchsorted(frames, m["frame"].to_numpy()) + offset
    ok = (row >= 0) & (row < len(frames))
    m = m.loc[ok].copy()
    m["frame"] = frames[row[ok]]
    m["stamp"] = stamps[row[ok]]
    m = m.sort_values(["frame", "det"], kind="stable").reset_index(drop=True)
    m["det"] = np.arange(len(m), dtype=np.int64)
    return MeasurementLog(m, log.odometry, log.dataset, log.gt_poses, log.gt_objects, source=log.source)


def simulate_office3d(cfg: SimulateConfig) -> MeasurementLog:
    """Preset `office3d`: a hand-held RGB-D camera in SE(3) (`scenes.handheld_path`: laps of a circle in a
    room at chest height, looking out at the walls, with pitch, roll and height wobble) and 28 objects of 7
    classes on shelves and tables along the walls (`scenes.office3d_objects`). Each detection is a 3D centroid
    with its own covariance, written as `cov`: along the ray it grows with the square of the range, across it
    with the range (as a depth camera's), `meas_sigma` at 1 m. Odometry noise per step: `odom_sigma_xy` on each
    axis, `odom_sigma_theta` on each rotation axis. Used: seed, n_poses, step, odom_sigma_*, max_range, fov_deg
    (horizontal; vertical 3/4 of it), meas_sigma, p_detect, and the noise lies of every preset."""
    rng = np.random.default_rng(cfg.seed)
    objects = scenes.office3d_objects(rng)
    truth = scenes.handheld_path(cfg.n_poses, cfg.step)
    T = to_matrices(truth)
    rel = np.linalg.inv(T[:-1]) @ T[1:]
    noise = rng.normal(0.0, 1.0, (len(rel), 6)) * ([cfg.odom_sigma_theta] * 3 + [cfg.odom_sigma_xy] * 3)
    odo = [T[0]]
    for r, e in zip(rel, noise, strict=True):
        odo.append(odo[-1] @ r @ se3_exp(e))
    obj_xyz = objects[["x", "y", "z"]].to_numpy()
    rows: list[tuple[int, str, float, np.ndarray, np.ndarray, int]] = []
    half_h, half_v = np.radians(cfg.fov_deg) / 2.0, np.radians(cfg.fov_deg) * 0.375
    for t, Tt in enumerate(T):
        local = (obj_xyz - Tt[:3, 3]) @ Tt[:3, :3]  # x forward, y left, z up
        rng_ = np.linalg.norm(local, axis=1)
        vis = (rng_ <= cfg.max_range) & (rng_ > 0.3) & (local[:, 0] > 0)
        vis &= (np.abs(np.arctan2(local[:, 1], local[:, 0])) <= half_h) & (np.abs(np.arctan2(local[:, 2], local[:, 0])) <= half_v)
        for k in np.flatnonzero(vis):
            if rng.random() >= cfg.p_detect:
                continue
            C = depth_covariance(local[k], cfg.meas_sigma)
            o = local[k] + np.linalg.cholesky(C) @ rng.normal(0.0, 1.0, 3) * cfg.meas_noise_scale
            rows.append((t, str(objects["label"].iloc[k]), float(rng.uniform(0.6, 1.0)), o, C, int(objects["object"].iloc[k])))
    n = len(truth)
    stamps = np.arange(n) * 0.1
    frame = np.array([r[0] for r in rows], dtype=np.int64)
    xyz = np.array([r[3] for r in rows]).reshape(-1, 3)
    meas = pd.DataFrame({"det": np.arange(len(rows), dtype=np.int64), "frame": frame, "stamp": stamps[frame],
                         "label": [r[1] for r in rows], "score": np.array([r[2] for r in rows]),
                         "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                         "cov": [r[4].ravel().tolist() for r in rows],
                         "gt_object": np.array([r[5] for r in rows], dtype=np.int64)})

    def pose_table(M: np.ndarray) -> pd.DataFrame:
        df = pd.DataFrame(from_matrices(M), columns=["x", "y", "z", "qx", "qy", "qz", "qw"])
        df.insert(0, "stamp", stamps)
        df.insert(0, "frame", np.arange(n, dtype=np.int64))
        return df

    dataset = {"planar": False, "classes": list(scenes.OFFICE3D_CLASSES),
               "sensor": {"max_range": cfg.max_range, "fov_deg": cfg.fov_deg, "p_detect": cfg.p_detect},
               "noise": {"odom_sigma_xy": cfg.odom_sigma_xy, "odom_sigma_theta": cfg.odom_sigma_theta,
                         "meas_sigma": cfg.meas_sigma},
               "source": f"npslam simulate --preset office3d --seed {cfg.seed}", "frame_id": "base_link"}
    return MeasurementLog(meas, pose_table(np.stack(odo)), dataset, pose_table(T), objects)


def depth_covariance(o: np.ndarray, sigma_1m: float) -> np.ndarray:
    """A depth camera's centroid covariance at sensor-frame position o: sigma_1m r^2 along the ray, sigma_1m r
    across it (r = range in m)."""
    r = float(np.linalg.norm(o))
    u = o / r
    along, across = (sigma_1m * r**2) ** 2, (sigma_1m * r) ** 2
    return np.asarray(across * np.eye(3) + (along - across) * np.outer(u, u))


def se3_exp(e: np.ndarray) -> np.ndarray:
    """4x4 of a small motion (rotation vector e[:3], translation e[3:]), gtsam's Pose3 tangent order."""
    from scipy.spatial.transform import Rotation

    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(e[:3]).as_matrix()
    M[:3, 3] = e[3:]
    return M

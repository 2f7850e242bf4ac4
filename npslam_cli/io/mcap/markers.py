"""Objects as they are drawn: each one's covariance ellipsoid (`ellipsoids`, `drawn`), as RViz markers
(`object_markers`) and as a Foxglove scene with its class and posterior (`object_scene`); a trajectory as
a nav_msgs/Path."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.io import cdr
from npslam_cli.io.artifacts import COV_COLUMNS
from npslam_cli.io.mcap.frames import MAP
from npslam_cli.reporting.palette import class_color

SIGMA = 3.0  # objects are drawn as their 3-sigma ellipsoid (97 % of a 3D Gaussian's mass)


MIN_EXTENT = 0.01  # m: no axis of an ellipsoid is drawn thinner (a planar map has no z variance)


FIXED_SIZE = 0.3  # m: an object with neither covariance nor spread (one measurement)


SPHERE, TEXT, DELETEALL = 2, 9, 3


_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def ellipsoids(objects: pd.DataFrame, sigma: float = SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """Orientation (K, 4 quaternions x y z qw) and diameters (K, 3 m) of each object's `sigma` ellipsoid: from the
    eigen-decomposition of its marginal covariance (`cov_xx` .. `cov_zz`) where the table has it, else a sphere
    from its isotropic `var`, else FIXED_SIZE; no axis below MIN_EXTENT."""
    k = len(objects)
    quat = np.tile(np.array(_IDENTITY), (k, 1))
    size = np.full((k, 3), FIXED_SIZE)
    if "var" in objects.columns:
        var = objects["var"].to_numpy(dtype=float)
        ok = np.isfinite(var) & (var > 0)
        size[ok] = 2.0 * sigma * np.sqrt(var[ok])[:, None]
    if all(c in objects.columns for c in COV_COLUMNS):
        xx, xy, xz, yy, yz, zz = objects[list(COV_COLUMNS)].to_numpy(dtype=float).T
        cov = np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2)
        ok = np.isfinite(cov).all(axis=(1, 2))
        if ok.any():
            vals, vecs = np.linalg.eigh(cov[ok])
            vecs[np.linalg.det(vecs) < 0, :, 2] *= -1.0  # a rotation, not a reflection
            q = Rotation.from_matrix(vecs).as_quat()
            q[q[:, 3] < 0] *= -1.0
            quat[ok] = q
            size[ok] = 2.0 * sigma * np.sqrt(np.clip(vals, 0.0, None))
    return quat, np.maximum(size, MIN_EXTENT)


def _labels(objects: pd.DataFrame) -> list[str]:
    """Class and id, and with a posterior (p_false, n_measurements) a second line with it."""
    labels = objects["label"].astype(str).tolist()
    ids = objects["object"].to_numpy(dtype=np.int64).tolist()
    if "p_false" not in objects.columns or "n_measurements" not in objects.columns:
        return [f"{lab} #{k}" for lab, k in zip(labels, ids, strict=True)]
    pf = objects["p_false"].to_numpy(dtype=float).tolist()
    n = objects["n_measurements"].to_numpy(dtype=np.int64).tolist()
    return [f"{lab} #{k}\np_false {p:.2f}, n {m}" for lab, k, p, m in zip(labels, ids, pf, n, strict=True)]


class Drawn(NamedTuple):
    """How each object of a table is drawn (lists, in table order): centre, ellipsoid orientation and diameters,
    label height above the centre, id, class and label text."""

    xyz: list[list[float]]
    quat: list[list[float]]
    size: list[list[float]]
    above: list[float]
    ids: list[int]
    labels: list[str]
    texts: list[bytes]


def drawn(objects: pd.DataFrame, sigma: float = SIGMA) -> Drawn:
    """Each object's `sigma` ellipsoid (`ellipsoids`) and label, for `object_markers` and `object_scene`."""
    quat, size = ellipsoids(objects, sigma)
    R = Rotation.from_quat(quat).as_matrix()
    half_z = np.sqrt(((R[:, 2, :] * size / 2.0) ** 2).sum(axis=1))  # the ellipsoid's vertical half-extent
    return Drawn(objects[["x", "y", "z"]].to_numpy(dtype=float).tolist(), quat.tolist(), size.tolist(), (half_z + 0.15).tolist(),
                 objects["object"].to_numpy(dtype=np.int64).tolist(), objects["label"].astype(str).tolist(),
                 [t.encode() for t in _labels(objects)])


def object_markers(objects: pd.DataFrame, classes: list[str], t: float, frame_id: str = MAP,
                   sigma: float = SIGMA, shapes: Drawn | None = None) -> bytes:
    """MarkerArray: a SPHERE scaled and turned to the object's `sigma` ellipsoid and a TEXT_VIEW_FACING label
    (class, id, p_false, n_measurements) per object, after a DELETEALL so old ones vanish (`shapes`: `drawn`'s
    result for `objects`, when the caller has it)."""
    sec, nsec = cdr.stamp(t)
    fid = frame_id.encode()
    d = shapes if shapes is not None else drawn(objects, sigma)
    colour = {lab: (*class_color(classes, lab), 0.6) for lab in set(d.labels)}
    white = (1.0, 1.0, 1.0, 0.9)
    c = cdr.marker_array(1 + 2 * len(d.ids))
    cdr.marker(c, fid, sec, nsec, b"objects", 0, SPHERE, DELETEALL, (0.0, 0.0, 0.0, *_IDENTITY), (0.1, 0.1, 0.1),
               (0.0, 0.0, 0.0, 0.9))
    for (x, y, z), q, s, h, k, lab, text in zip(d.xyz, d.quat, d.size, d.above, d.ids, d.labels, d.texts, strict=True):
        cdr.marker(c, fid, sec, nsec, b"objects", k, SPHERE, 0, (x, y, z, *q), tuple(s), colour[lab])
        cdr.marker(c, fid, sec, nsec, b"labels", k, TEXT, 0, (x, y, z + h, *_IDENTITY), (0.2, 0.2, 0.2), white, text)
    return c.bytes()


def _metadata(objects: pd.DataFrame) -> list[list[tuple[bytes, bytes]]]:
    """Per object: its class, the posterior of that class, p_false and n_measurements (what the table has of them)."""
    labels = objects["label"].astype(str).tolist()
    cols: list[tuple[bytes, list[str]]] = [(b"class", labels)]
    if all(f"p_{lab}" in objects.columns for lab in set(labels)):
        lab_arr, p_class = np.asarray(labels, dtype=object), np.zeros(len(labels))
        for lab in set(labels):
            on = lab_arr == lab
            p_class[on] = objects[f"p_{lab}"].to_numpy(dtype=float)[on]
        cols.append((b"p_class", [f"{v:.4f}" for v in p_class.tolist()]))
    if "p_false" in objects.columns:
        cols.append((b"p_false", [f"{v:.4f}" for v in objects["p_false"].to_numpy(dtype=float).tolist()]))
    if "n_measurements" in objects.columns:
        cols.append((b"n_measurements", [str(v) for v in objects["n_measurements"].to_numpy(dtype=np.int64).tolist()]))
    keys = [k for k, _ in cols]
    return [list(zip(keys, (v.encode() for v in row), strict=True)) for row in zip(*(v for _, v in cols), strict=True)]


def object_scene(objects: pd.DataFrame, classes: list[str], t: float, frame_id: str = MAP, sigma: float = SIGMA,
                 shapes: Drawn | None = None) -> bytes:
    """foxglove_msgs/SceneUpdate: one entity per object (id = object id) with its `sigma` ellipsoid, its label as
    text and as metadata its class, that class's posterior, p_false and n_measurements, after deleting every
    earlier entity."""
    sec, nsec = cdr.stamp(t)
    fid = frame_id.encode()
    d = shapes if shapes is not None else drawn(objects, sigma)
    colour = {lab: (*class_color(classes, lab), 0.6) for lab in set(d.labels)}
    white = (1.0, 1.0, 1.0, 1.0)
    c = cdr.scene_update(len(d.ids), (sec, nsec))
    for (x, y, z), q, s, h, k, lab, text, meta in zip(d.xyz, d.quat, d.size, d.above, d.ids, d.labels, d.texts,
                                                      _metadata(objects), strict=True):
        cdr.scene_entity(c, sec, nsec, fid, str(k).encode(), meta, [((x, y, z, *q), tuple(s), colour[lab])],
                         [((x, y, z + h, *_IDENTITY), 0.15, white, text)])
    return c.bytes()


def path_message(poses: pd.DataFrame, frame_id: str) -> bytes:
    """nav_msgs/Path of a pose table (stamp, x y z qx qy qz qw)."""
    return cdr.path(frame_id.encode(), poses["stamp"].to_numpy(dtype=float), poses[POSE_COLUMNS].to_numpy(dtype=float))

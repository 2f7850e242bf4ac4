"""How far the measurements of one real object lie from each other, with the true camera poses.

With the ground-truth poses every measurement is put in the world. The objects are then found from the
measurements themselves, per class: average-linkage agglomerative clustering (scipy) of the world
positions, cut at `cut` m (average linkage joins look-alike chairs 0.5 m apart only when their
measurements overlap that much), each cluster with at least `min_size` measurements being one object
(smaller ones are false or rare boxes and are left out). The scatter of a measurement is its distance to
its object's component-wise median. Per class: the median and RMS scatter, the objects and measurements,
and how the covariance ingest states compares: `stated_over_measured` = sqrt(median chi-square(3) /
median Mahalanobis d^2) (1: the stated covariance is what the measurements do; < 1: it claims more
precision than they have). The object's median comes from the same measurements, which makes the figures
slightly smaller than against a surveyed centre.

`python -m npslam_cli.sources.ingest.scatter LOG [--cut 0.4]` prints the table of a detect-ingest log that
has ground truth.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from npslam_cli.core.geometry import POSE_COLUMNS, rotate_covariances, sensor_to_world, to_matrices
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MeasurementLog

CHI2_3_MEDIAN = 2.3659738843753377  # median of a chi-square with 3 degrees of freedom


def world_measurements(log: MeasurementLog) -> tuple[pd.DataFrame, np.ndarray]:
    """The measurements with their world position (wx, wy, wz) under the true poses, and their world covariances."""
    if log.gt_poses is None:
        raise InputError(log.source or Path("."), "the scatter of the measurements needs the ground-truth poses")
    gt = log.gt_poses.set_index("frame")
    m = log.measurements[log.measurements["frame"].isin(gt.index)].reset_index(drop=True)
    T = to_matrices(gt.loc[m["frame"], POSE_COLUMNS].to_numpy(dtype=float))
    w = sensor_to_world(T, m[["x", "y", "z"]].to_numpy(dtype=float))
    cov = rotate_covariances(T, np.stack([np.asarray(c, dtype=float).reshape(3, 3) for c in m["cov"]]))
    return m.assign(wx=w[:, 0], wy=w[:, 1], wz=w[:, 2]), cov


def objects_of(points: np.ndarray, cut: float) -> np.ndarray:
    """Cluster label per world point (average linkage, cut at `cut` m)."""
    from scipy.cluster.hierarchy import fcluster, linkage

    if len(points) < 2:
        return np.zeros(len(points), dtype=np.int64)
    return np.asarray(fcluster(linkage(points, method="average"), t=cut, criterion="distance"), dtype=np.int64)


def measurement_scatter(log: MeasurementLog, cut: float = 0.4, min_size: int = 5) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per class (and `all`): objects, measurements, median and RMS scatter (m), stated over measured; and
    per measurement its object (-1: left out) and scatter."""
    m, cov = world_measurements(log)
    obj = np.full(len(m), -1, dtype=np.int64)
    err = np.full(len(m), np.nan)
    d2 = np.full(len(m), np.nan)
    next_id = 0
    for label in sorted(set(m["label"])):
        idx = np.flatnonzero(m["label"].to_numpy() == label)
        pts = m.loc[idx, ["wx", "wy", "wz"]].to_numpy()
        lab = objects_of(pts, cut)
        for c in np.unique(lab):
            members = idx[lab == c]
            if len(members) < min_size:
                continue
            p = pts[lab == c]
            e = p - np.median(p, axis=0)
            obj[members] = next_id
            err[members] = np.linalg.norm(e, axis=1)
            d2[members] = np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov[members]), e)
            next_id += 1
    per = m.assign(object=obj, scatter=err, d2=d2)
    rows = []
    kept = per[per["object"] >= 0]
    for label, g in [*kept.groupby("label"), ("all", kept)]:
        if len(g) == 0:
            continue
        rows.append({"class": label, "objects": int(g["object"].nunique()), "measurements": len(g),
                     "median [m]": float(g["scatter"].median()),
                     "rms [m]": float(np.sqrt(np.mean(g["scatter"] ** 2))),
                     "stated/measured": float(np.sqrt(CHI2_3_MEDIAN / max(float(g["d2"].median()), 1e-12)))})
    return pd.DataFrame(rows), per


def markdown(table: pd.DataFrame) -> str:
    """The table as Markdown (floats to 3 decimals)."""
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---:" if c != "class" else "---" for c in cols) + "|"]
    for r in table.itertuples(index=False):
        lines.append("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import argparse

    from npslam_cli.io.artifacts import read_log

    ap = argparse.ArgumentParser(prog="python -m npslam_cli.sources.ingest.scatter", description=__doc__.split("\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--cut", type=float, default=0.4)
    ap.add_argument("--min-size", type=int, default=5)
    a = ap.parse_args(argv)
    try:
        table, _ = measurement_scatter(read_log(a.log), a.cut, a.min_size)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(markdown(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())

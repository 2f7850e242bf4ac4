"""Metrics: trajectory (evo), objects against ground truth (Hungarian), association (scikit-learn),
and the ground-truth-free ones of the paper's real-data comparison."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from npslam_cli.io.artifacts import MapResult, MeasurementLog


def _evo_traj(df: pd.DataFrame) -> Any:
    from npslam_cli.reporting.evo_results import evo_traj

    return evo_traj(df)


def frames_differ(est: pd.DataFrame, ref: pd.DataFrame, tol: float = 1e-6) -> bool:
    """True when the estimate does not start where the reference starts (different world frames)."""
    a = est.sort_values("frame").iloc[0][["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(dtype=float)
    b = ref.sort_values("frame").iloc[0][["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(dtype=float)
    qa, qb = a[3:] / np.linalg.norm(a[3:]), b[3:] / np.linalg.norm(b[3:])
    return bool(np.abs(a[:3] - b[:3]).max() > tol or 1.0 - abs(float(qa @ qb)) > tol)


def alignment(est: pd.DataFrame, ref: pd.DataFrame, align: str = "auto",
              planar: bool = False) -> tuple[str, np.ndarray | None]:
    """The alignment used ("none", "se2", "se3") and the 4x4 transform taking the estimate's
    frame to the reference's (evo's Umeyama on the time-associated positions), or None.

    align: "always" aligns (SE(2) for planar logs, SE(3) otherwise; evo's `--align`), "auto" only
    when the frames differ, "se2"/"se3" with that group, "none" never.
    """
    from evo.core import sync
    from evo.core.geometry import umeyama_alignment

    group = "se2" if planar else "se3"
    kind = {"always": group, "auto": group if frames_differ(est, ref) else "none"}.get(align, align)
    if kind == "none":
        return kind, None
    from evo.core.geometry import GeometryException

    r, e = sync.associate_trajectories(_evo_traj(ref), _evo_traj(est), max_diff=0.02)
    d = 2 if kind == "se2" else 3
    try:
        R, t, _ = umeyama_alignment(e.positions_xyz[:, :d].T, r.positions_xyz[:, :d].T, False)
    except GeometryException:  # degenerate (one pose, a standstill, a straight line in 3D): nothing to align
        return "none", None
    T = np.eye(4)
    T[:d, :d], T[:d, 3] = R, t
    return kind, T


MIN_COVERAGE = 0.5  # share of a map's poses the ground truth must cover for trajectory (and aligned object) metrics


def trajectory_errors(est: pd.DataFrame, ref: pd.DataFrame, align: str = "auto", rpe_delta: float = 10,
                      planar: bool = False, aligned: tuple[str, np.ndarray | None] | None = None,
                      rpe_unit: str = "frames", skipped: dict[str, str] | None = None) -> dict[str, Any]:
    """ATE and RPE with evo (`evo_results`: translation in m and rotation angle in degrees, each with evo's rmse,
    mean, median, std, min and max: ate_rmse, ate_rot_mean, rpe_max, ...), after `alignment` (see there for
    `align`; pass `aligned`, alignment's result, when the caller has it already), and `ate_poses`, the poses
    compared (those with a ground-truth stamp). The RPE compares pose pairs `rpe_delta` apart in `rpe_unit`
    (frames, m travelled, deg or rad turned: evo's --delta_unit); it is left out when no pair is that far
    apart, and `skipped` (when given) says so."""
    from npslam_cli.reporting.evo_results import associated, evo_results, statistics

    kind, T = aligned if aligned is not None else alignment(est, ref, align, planar)
    r, e = associated(est, ref, T)
    out: dict[str, Any] = {"aligned": kind, "rpe_delta": rpe_delta, "rpe_unit": rpe_unit, "ate_poses": int(r.num_poses)}
    out.update(statistics(evo_results(r, e, rpe_delta, rpe_unit)))
    why = f"no pose pair report.rpe_delta = {rpe_delta:g} {rpe_unit} apart among the {r.num_poses} poses compared"
    if "rpe_rmse" not in out and skipped is not None:
        skipped["rpe"] = f"{why} (lower report.rpe_delta)"
    return out


def object_errors(objects: pd.DataFrame, gt: pd.DataFrame, gate: float, planar: bool) -> dict[str, Any]:
    """One-to-one Hungarian matching of estimated to true objects within `gate` meters."""
    cols = ["x", "y"] if planar else ["x", "y", "z"]
    est = objects[cols].to_numpy(dtype=float)
    ref = gt[cols].to_numpy(dtype=float)
    out: dict[str, Any] = {"n_true": len(ref), "n_estimated": len(est), "count_error": len(est) - len(ref)}
    if len(est) == 0 or len(ref) == 0:
        out.update(matched=0, mean_matched_distance=float("nan"), false_objects=len(est), missed_objects=len(ref),
                   class_accuracy=float("nan"))
        return out
    D = np.linalg.norm(ref[:, None, :] - est[None, :, :], axis=2)
    cost = np.where(gate >= D, D, 1e6)
    ri, ci = linear_sum_assignment(cost)
    ok = D[ri, ci] <= gate
    ri, ci = ri[ok], ci[ok]
    labels_ok = gt["label"].to_numpy()[ri] == objects["label"].to_numpy()[ci]
    out.update(matched=int(ok.sum()), mean_matched_distance=float(D[ri, ci].mean()) if ok.any() else float("nan"),
               false_objects=int(len(est) - ok.sum()), missed_objects=int(len(ref) - ok.sum()),
               class_accuracy=float(labels_ok.mean()) if ok.any() else float("nan"))
    return out


def association_scores(assoc: pd.DataFrame, meas: pd.DataFrame) -> dict[str, float]:
    """ARI, NMI and purity of the estimated clusters against `gt_object` (outliers = one label)."""
    from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score
    from sklearn.metrics.cluster import contingency_matrix

    m = meas[["det", "gt_object"]].merge(assoc, on="det")
    truth, est = m["gt_object"].to_numpy(), m["object"].to_numpy()
    c = contingency_matrix(truth, est)
    return {"ari": float(adjusted_rand_score(truth, est)), "nmi": float(normalized_mutual_info_score(truth, est)),
            "purity": float(c.max(axis=0).sum() / c.sum())}


def map_statistics(result: MapResult) -> dict[str, Any]:
    """The metrics that need no ground truth (the paper's real-data comparison)."""
    objs = result.objects
    var = objs.loc[objs["n_measurements"] > 1, "var"] if "var" in objs.columns else pd.Series(dtype=float)
    return {"n_objects": len(objs), "n_inliers": int((result.associations["object"] >= 0).sum()),
            "n_measurements": len(result.associations),
            "mean_object_variance": float(var.mean()) if len(var) else float("nan"),
            "iterations": int(result.iterations["iteration"].max()) if result.iterations is not None else 0,
            **held_counts(result)}


def held_counts(result: MapResult) -> dict[str, int]:
    """The variables gtsam found indeterminate that the solver held with a weak prior, in all and per place
    (solver_notes.json); nothing when it held none."""
    counts = (result.notes or {}).get("held_counts", {})
    if not counts:
        return {}
    return {"n_held": int(sum(counts.values())), **{f"n_held ({where})": int(n) for where, n in counts.items()}}


def evaluate(result: MapResult, log: MeasurementLog, gate: float = 0.5, rpe_delta: float = 10,
             align: str = "always", rpe_unit: str = "frames") -> dict[str, Any]:
    """Every metric the log allows; `skipped` says which were left out and why. Trajectory and objects are
    compared after `alignment` (default: always, as evo's APE with --align; the gauge of a long log's
    map is not observable)."""
    out: dict[str, Any] = {"method": result.method, **map_statistics(result)}
    skipped: dict[str, str] = {}
    objects = result.objects
    partial = None  # why the objects cannot be compared: an alignment resting on too few poses
    if log.gt_poses is not None:
        kind, T = alignment(result.poses, log.gt_poses, align, log.planar)
        traj = trajectory_errors(result.poses, log.gt_poses, rpe_delta=rpe_delta, planar=log.planar, aligned=(kind, T),
                                 rpe_unit=rpe_unit, skipped=skipped)
        out["n_poses"] = len(result.poses)
        if traj["ate_poses"] < MIN_COVERAGE * len(result.poses):
            why = (f"the ground truth covers {traj['ate_poses']} of the {len(result.poses)} poses (below "
                   f"{MIN_COVERAGE:.0%}): an error over that part would not be the map's")
            skipped.pop("rpe", None)
            skipped["trajectory"] = why
            out["ate_poses"] = traj["ate_poses"]
            partial = why if T is not None else None
        else:
            out.update(traj)
        if T is not None:  # objects live in the estimate's frame: compare them in the reference's
            objects = objects.copy()
            xyz = objects[["x", "y", "z"]].to_numpy(dtype=float)
            objects[["x", "y", "z"]] = xyz @ T[:3, :3].T + T[:3, 3]
    else:
        skipped["trajectory"] = "no ground_truth/poses.parquet in the log"
    if partial is not None:
        skipped["objects"] = f"aligned to the ground truth on too few poses: {partial}"
    elif log.gt_objects is not None:
        out.update(object_errors(objects, log.gt_objects, gate, log.planar))
    else:
        skipped["objects"] = "no ground_truth/objects.parquet in the log"
    if "gt_object" in log.measurements.columns:
        out.update(association_scores(result.associations, log.measurements))
    else:
        skipped["association"] = "no gt_object column in measurements.parquet"
    out.update(noise_metrics(result, log))
    out["skipped"] = skipped
    return out


def noise_metrics(result: MapResult, log: MeasurementLog) -> dict[str, Any]:
    """The noise a method estimated beside what the log stated (`noise_*`, `stated_*`), and where a simulation
    says what it drew (dataset.json `drawn_noise`), each estimate over the drawn sigma (`noise_ratio_*`)."""
    if not result.noise or not result.noise.get("estimated"):
        return {}
    est, stated = result.noise["estimate"], result.noise["stated"]
    out: dict[str, Any] = {}
    drawn = log.dataset.get("drawn_noise") or {}
    said = log.dataset.get("noise") or {}
    for k in ("meas_sigma", "odom_sigma_xy", "odom_sigma_theta"):
        out[f"noise_{k}"] = float(est[k])
        out[f"stated_{k}"] = float(stated[k])
        if k in drawn and k in said:
            # estimated over stated (as the method states it: per-measurement covariances where the log has them),
            # over drawn over stated (as dataset.json states it)
            out[f"noise_ratio_{k}"] = (float(est[k]) / float(stated[k])) / (float(drawn[k]) / float(said[k]))
    return out

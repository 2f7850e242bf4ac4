"""The trajectory errors as evo gives them: `evo.main_ape.ape` / `evo.main_rpe.rpe` results (translation in m,
rotation angle in degrees) with evo's statistics (rmse, mean, median, std, min, max), evo result archives
(`evo_res` and `file_interface.load_res_file` read them) and evo's own plots (xyz and roll-pitch-yaw over time,
the trajectory coloured by its error).

The estimate comes in already aligned (`metrics.alignment`: SE(2) for planar logs, which evo's `--align` has not),
so evo aligns nothing again.
"""

from __future__ import annotations

import contextlib
import copy
import io
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

# result name -> (evo metric, pose relation): the archive is METHOD_<name>.zip
RESULTS = {"ape_trans": ("ape", "translation_part"), "ape_rot": ("ape", "rotation_angle_deg"),
           "rpe_trans": ("rpe", "translation_part"), "rpe_rot": ("rpe", "rotation_angle_deg")}
# metrics.json key prefix of each result; the statistics are evo's StatisticsType names
PREFIX = {"ape_trans": "ate", "ape_rot": "ate_rot", "rpe_trans": "rpe", "rpe_rot": "rpe_rot"}
STATISTICS = ("rmse", "mean", "median", "std", "min", "max")
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # the date of every member of a result archive (the zip format's first)
RPE_UNITS = {"frames": "frames", "m": "meters", "deg": "degrees", "rad": "radians"}  # report.rpe_unit: evo's Unit


def evo_traj(df: pd.DataFrame) -> Any:
    """A pose table as evo's PoseTrajectory3D."""
    from evo.core.trajectory import PoseTrajectory3D

    q = df[["qw", "qx", "qy", "qz"]].to_numpy(dtype=float)
    return PoseTrajectory3D(df[["x", "y", "z"]].to_numpy(dtype=float), q, df["stamp"].to_numpy(dtype=float))


def associated(est: pd.DataFrame, ref: pd.DataFrame, T: np.ndarray | None) -> tuple[Any, Any]:
    """Reference and estimate associated by stamp (evo, 0.02 s), the estimate moved by `T` (the alignment)."""
    from evo.core import sync

    r, e = sync.associate_trajectories(evo_traj(ref), evo_traj(est), max_diff=0.02)
    if T is not None:
        e = copy.deepcopy(e)
        e.transform(T)
    return r, e


def evo_results(r: Any, e: Any, rpe_delta: float = 10, rpe_unit: str = "frames") -> dict[str, Any]:
    """evo's Result of each of RESULTS for the associated, aligned pair (left unchanged); the RPE ones are left out when no pose
    pair is `rpe_delta` apart (a short or straight trajectory)."""
    from evo import main_ape, main_rpe
    from evo.core import filters, metrics
    from evo.core.units import Unit

    out: dict[str, Any] = {}
    for name, (kind, relation) in RESULTS.items():
        rel = metrics.PoseRelation[relation]
        # evo's rpe reduces the trajectories it is given to the pose pairs it used: each call gets its own copies
        rc, ec = copy.deepcopy(r), copy.deepcopy(e)
        if kind == "ape":
            out[name] = main_ape.ape(rc, ec, rel)
        elif rpe_unit != "frames" or r.num_poses > rpe_delta:
            try:
                out[name] = main_rpe.rpe(rc, ec, rel, delta=rpe_delta, delta_unit=Unit[RPE_UNITS[rpe_unit]], all_pairs=False)
            except filters.FilterException:
                continue
    return out


def statistics(results: dict[str, Any]) -> dict[str, float]:
    """Flat metrics: ate_rmse, ate_mean, ..., ate_rot_rmse (deg), rpe_rmse, rpe_rot_max, ... from evo's stats."""
    return {f"{PREFIX[name]}_{s}": float(res.stats[s]) for name, res in results.items() for s in STATISTICS}


def write_archives(results: dict[str, dict[str, Any]], folder: Path) -> list[Path]:
    """evo's result archive of every method's results (`folder/METHOD_ape_trans.zip`, ...), named for evo_res."""
    from evo.tools import file_interface

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for method, by_name in results.items():
        for name, res in by_name.items():
            res = copy.deepcopy(res)
            res.info["title"] = f"{method} {name}"
            res.info["est_name"] = method
            path = folder / f"{method}_{name}.zip"
            buffer = io.BytesIO()
            file_interface.save_res_file(buffer, res)
            path.write_bytes(deterministic_zip(buffer.getvalue()))
            written.append(path)
    return written


def deterministic_zip(data: bytes) -> bytes:
    """The archive `data` with every member's date set to ZIP_EPOCH (evo's writer stamps them with the clock), in
    evo's order and compression: the same results give the same bytes on every run."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            member = zipfile.ZipInfo(info.filename, date_time=ZIP_EPOCH)
            member.compress_type, member.external_attr = info.compress_type, info.external_attr
            dst.writestr(member, src.read(info))
    return out.getvalue()


def _plot_module() -> Any:
    """evo.tools.plot: its first import on a machine writes ~/.evo/settings.json and says so on stdout, which is the
    command's table; that line is dropped. The import also sets matplotlib's global style (seaborn's theme,
    constrained layout, which breaks a later figure's colorbar with tight_layout): `draw_plots` imports it inside
    an rc_context, so the style holds for evo's plots only."""
    with contextlib.redirect_stdout(io.StringIO()):
        from evo.tools import plot
    return plot


def draw_plots(ref: Any, estimates: dict[str, tuple[Any, dict[str, Any]]], folder: Path) -> list[str]:
    """evo's plots into `folder`: traj_xyz.png and traj_rpy.png (every method and the reference over time) and
    ape_<method>.png (the trajectory coloured by its translational APE), in evo's style, which is undone after.
    `estimates`: method -> (aligned estimate, its results). Returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    with matplotlib.rc_context():
        plot = _plot_module()
        plot.apply_settings(plot.SETTINGS)  # evo's look (the import applied it only the first time)
        matplotlib.use("Agg")  # evo's settings name a backend of their own
        return _draw(plot, ref, estimates, folder)


def _draw(plot: Any, ref: Any, estimates: dict[str, tuple[Any, dict[str, Any]]], folder: Path) -> list[str]:
    """draw_plots' figures, with evo's plot module and style in place."""
    import matplotlib.pyplot as plt

    names = []
    t0 = float(ref.timestamps[0])
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for kind, draw, rows in (("xyz", plot.traj_xyz, 3), ("rpy", plot.traj_rpy, 3)):
        fig, axarr = plt.subplots(rows, sharex=True, figsize=(8, 7))
        draw(axarr, ref, style="--", color="gray", label="reference", start_timestamp=t0)
        for k, (method, (est, _)) in enumerate(estimates.items()):
            draw(axarr, est, color=colors[k % len(colors)], label=method, start_timestamp=t0)
        fig.suptitle("position over time" if kind == "xyz" else "roll, pitch, yaw over time")
        fig.savefig(folder / f"traj_{kind}.png", dpi=110)
        plt.close(fig)
        names.append(f"traj_{kind}.png")
    for method, (est, results) in estimates.items():
        if "ape_trans" not in results:
            continue
        err = results["ape_trans"].np_arrays["error_array"]
        fig = plt.figure(figsize=(7, 6))
        ax = plot.prepare_axis(fig, plot.PlotMode.xy)
        plot.traj(ax, plot.PlotMode.xy, ref, style="--", color="gray", label="reference")
        plot.traj_colormap(ax, est, err, plot.PlotMode.xy, min_map=float(err.min()), max_map=float(err.max()),
                           title=f"{method}: APE (translation, m) along the trajectory", fig=fig)
        fig.savefig(folder / f"ape_{method}.png", dpi=110)
        plt.close(fig)
        names.append(f"ape_{method}.png")
    return names


def write_evo(results: dict[str, Any], gt_poses: pd.DataFrame, transforms: dict[str, np.ndarray | None], cfg: Any,
              folder: Path) -> list[str]:
    """The report's `evo/` folder: each method's result archives and evo's plots (`results`: method -> MapResult,
    `transforms`: the alignment each method's metrics used; `cfg`: the report section)."""
    runs: dict[str, tuple[Any, dict[str, Any]]] = {}
    ref = None
    for method, res in results.items():
        r, e = associated(res.poses, gt_poses, transforms.get(method))
        runs[method] = (e, evo_results(r, e, cfg.rpe_delta, cfg.rpe_unit))
        ref = ref if ref is not None and ref.num_poses >= r.num_poses else r
    if ref is None:
        return []
    names = [p.name for p in write_archives({m: v[1] for m, v in runs.items()}, folder)]
    return names + draw_plots(ref, runs, folder)

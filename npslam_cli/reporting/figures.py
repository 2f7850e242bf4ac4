"""The paper's figures with matplotlib (Agg): scenes top-down in meters, equal aspect, one colour per class.

Each function draws one figure and saves it as PNG; `report.py` decides which ones a run allows.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from npslam_cli.io.artifacts import MapResult, MeasurementLog  # noqa: E402
from npslam_cli.reporting.palette import class_color  # noqa: E402

DPI = 110


def _class_handles(classes: list[str]) -> list[Line2D]:
    return [Line2D([], [], marker="o", ls="", color=class_color(classes, c), label=c, ms=7) for c in classes]


View = tuple[str, str]


def top_view(log: MeasurementLog) -> View:
    """The two world axes to draw: x/y for planar logs, else the two along which the trajectory
    spreads most (a camera-frame world such as the Stata log's has its floor in x/z)."""
    if log.planar:
        return ("x", "y")
    poses = log.gt_poses if log.gt_poses is not None else log.odometry  # figures draw in the ground truth's frame
    ext = (poses[["x", "y", "z"]].max() - poses[["x", "y", "z"]].min()).sort_values(ascending=False)
    a, b = sorted(ext.index[:2], key="xyz".index)
    return (str(a), str(b))


def _aspect(tables: list[pd.DataFrame | None], view: View) -> float:
    """Height / width of the drawn area (so panels are not mostly blank), clipped to [0.35, 1.6]."""
    pts = np.concatenate([t[list(view)].to_numpy(dtype=float) for t in tables if t is not None and len(t)])
    ext = pts.max(axis=0) - pts.min(axis=0) + 0.5
    return float(np.clip(ext[1] / ext[0], 0.35, 1.6))


def _frame(ax: Axes, title: str, view: View) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(f"{view[0]} [m]")
    ax.set_ylabel(f"{view[1]} [m]")
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, lw=0.3, alpha=0.5)


def _trajectory(ax: Axes, poses: pd.DataFrame, view: View, color: str = "0.25", label: str | None = "trajectory",
                lw: float = 0.9, ls: str = "-") -> None:
    ax.plot(poses[view[0]], poses[view[1]], color=color, lw=lw, ls=ls, label=label, zorder=1)


def _objects(ax: Axes, objects: pd.DataFrame, classes: list[str], view: View, size: float = 60, marker: str = "o",
             edge: str = "k", zorder: int = 3) -> None:
    if len(objects) == 0:
        return
    colors = [class_color(classes, str(lab)) for lab in objects["label"]]
    ax.scatter(objects[view[0]], objects[view[1]], c=colors, s=size, marker=marker, edgecolors=edge, linewidths=0.6,
               zorder=zorder)


def _gt_objects(ax: Axes, gt: pd.DataFrame | None, view: View) -> None:
    if gt is not None and len(gt):
        ax.scatter(gt[view[0]], gt[view[1]], marker="x", c="k", s=45, linewidths=1.2, zorder=4, label="true object")


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _legend(fig: plt.Figure, classes: list[str], extra: list[Line2D]) -> None:
    """Lay the figure out, then one legend below it (classes, then the line and marker kinds)."""
    handles = _class_handles(classes) + extra
    fig.tight_layout()
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), 8), fontsize=9, frameon=False,
               bbox_to_anchor=(0.5, 0.0))


_TRAJ = Line2D([], [], color="0.25", lw=1.2, label="trajectory")
_GT_TRAJ = Line2D([], [], color="k", lw=1.0, ls="--", label="true trajectory")
_GT_OBJ = Line2D([], [], color="k", marker="x", ls="", ms=7, label="true object")
_DET = Line2D([], [], color="0.5", marker=".", ls="", ms=6, label="detection (FbF object)")


def ground_truth_scene(log: MeasurementLog, path: Path) -> Path:
    """Figure 1: the true trajectory and (when known) objects, coloured by class."""
    assert log.gt_poses is not None
    classes = list(log.dataset["classes"])
    view = top_view(log)
    fig, ax = plt.subplots(figsize=(6.5, 6.5 * _aspect([log.gt_poses, log.gt_objects], view)))
    _trajectory(ax, log.gt_poses, view, color="k", lw=1.0, label="true trajectory")
    if log.gt_objects is not None:
        _objects(ax, log.gt_objects, classes, view, size=110)
    n = len(log.gt_objects) if log.gt_objects is not None else 0
    n_obj = f"{n} object{'s' if n != 1 else ''}" if log.gt_objects is not None else "no true objects known"
    _frame(ax, f"ground truth: {n_obj}, {len(log.gt_poses)} poses", view)
    _legend(fig, classes, [Line2D([], [], color="k", lw=1.0, label="true trajectory")])
    return _save(fig, path)


def fbf_scene(log: MeasurementLog, fbf: MapResult, path: Path) -> Path:
    """Figure 2: the frame-by-frame initialization, dead reckoning and one object per detection."""
    classes = list(log.dataset["classes"])
    view = top_view(log)
    fig, ax = plt.subplots(figsize=(6.5, 6.5 * _aspect([log.gt_poses, fbf.poses, fbf.objects], view)))
    if log.gt_poses is not None:
        _trajectory(ax, log.gt_poses, view, color="k", lw=0.8, ls="--", label=None)
    _trajectory(ax, fbf.poses, view)
    _objects(ax, fbf.objects, classes, view, size=9, edge="none")
    _gt_objects(ax, log.gt_objects, view)
    _frame(ax, f"frame-by-frame initialization: {len(fbf.objects)} objects (one per detection)", view)
    extra = [_TRAJ] + ([_GT_TRAJ] if log.gt_poses is not None else []) + ([_GT_OBJ] if log.gt_objects is not None else [])
    _legend(fig, classes, extra)
    return _save(fig, path)


def _grid(n: int, cols: int = 4) -> tuple[int, int]:
    c = min(n, cols)
    return int(math.ceil(n / c)), c


def iteration_scenes(log: MeasurementLog, result: MapResult, path: Path) -> Path:
    """Figure 3: the map after each iteration, the object count in each panel's title."""
    classes = list(log.dataset["classes"])
    view = top_view(log)
    assert result.iteration_objects is not None
    its = sorted(result.iteration_objects["iteration"].unique())
    rows, cols = _grid(len(its))
    a = _aspect([log.gt_poses, result.poses, result.iteration_objects], view)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.6 * a * rows + 0.4), squeeze=False,
                             sharex=True, sharey=True)
    by_it = dict(tuple(result.iteration_objects.groupby("iteration")))
    poses_by_it = dict(tuple(result.iteration_poses.groupby("iteration"))) if result.iteration_poses is not None else {}
    for ax, it in zip(axes.flat, its, strict=False):
        objs = by_it[it]
        _trajectory(ax, poses_by_it.get(it, result.poses), view, label=None, lw=0.7)
        _objects(ax, objs, classes, view, size=10 if len(objs) > 100 else 40, edge="none" if len(objs) > 100 else "k")
        _gt_objects(ax, log.gt_objects, view)
        _frame(ax, f"iteration {int(it)}: {len(objs)} objects" if it else f"FbF: {len(objs)} objects", view)
    for ax in list(axes.flat)[len(its):]:
        ax.axis("off")
    fig.suptitle(f"{result.method}: the map after each iteration", fontsize=11, y=1.01)
    extra = [_TRAJ] + ([_GT_OBJ] if log.gt_objects is not None else [])
    _legend(fig, classes, extra)
    return _save(fig, path)


def methods_scenes(log: MeasurementLog, results: dict[str, MapResult], path: Path) -> Path:
    """Figure 4: every method's trajectory and objects on the same scene."""
    classes = list(log.dataset["classes"])
    view = top_view(log)
    rows, cols = _grid(len(results), cols=2 if len(results) == 4 else 3)
    a = _aspect([log.gt_poses] + [t for r in results.values() for t in (r.poses, r.objects)], view)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 4.4 * a * rows + 0.4), squeeze=False,
                             sharex=True, sharey=True)
    for ax, (name, r) in zip(axes.flat, results.items(), strict=False):
        if log.gt_poses is not None:
            _trajectory(ax, log.gt_poses, view, color="k", lw=0.7, ls="--", label=None)
        _trajectory(ax, r.poses, view, label=None)
        many = len(r.objects) > 100
        _objects(ax, r.objects, classes, view, size=9 if many else 55, edge="none" if many else "k")
        _gt_objects(ax, log.gt_objects, view)
        _frame(ax, f"{name}: {len(r.objects)} object{'s' if len(r.objects) != 1 else ''}", view)
    for ax in list(axes.flat)[len(results):]:
        ax.axis("off")
    extra = [_TRAJ] + ([_GT_TRAJ] if log.gt_poses is not None else []) + ([_GT_OBJ] if log.gt_objects is not None else [])
    _legend(fig, classes, extra)
    return _save(fig, path)


ERROR_BARS = [("ate_rmse", "ATE RMSE [m]"), ("rpe_rmse", "RPE RMSE [m]"), ("mean_matched_distance", "object error [m]"),
              ("count_error", "object count error"), ("mean_object_variance", "object variance [m²]")]


def error_bars(metrics: dict[str, dict[str, Any]], path: Path) -> Path | None:
    """Figure 5: a bar chart per error, one bar per method (only the errors every run has)."""
    names = list(metrics)
    keys = [(k, h) for k, h in ERROR_BARS
            if any(isinstance(m.get(k), (int, float)) and not _nan(m.get(k)) for m in metrics.values())]
    if not keys:
        return None
    fig, axes = plt.subplots(1, len(keys), figsize=(3.3 * len(keys), 3.4), squeeze=False)
    for ax, (k, h) in zip(axes.flat, keys, strict=True):
        vals = [np.nan if _nan(metrics[n].get(k)) else float(metrics[n][k]) for n in names]
        bars = ax.bar(names, vals, color=[f"C{i}" for i in range(len(names))])
        ax.bar_label(bars, labels=["-" if _nan(v) else f"{v:.3g}" for v in vals], fontsize=8)
        ax.set_title(h, fontsize=10)
        ax.tick_params(axis="x", rotation=35, labelsize=8)
        ax.grid(True, axis="y", lw=0.3, alpha=0.5)
        if k == "count_error":
            ax.axhline(0, color="k", lw=0.6)
    fig.tight_layout()
    return _save(fig, path)


def _nan(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def solved_iterations(iterations: pd.DataFrame) -> pd.DataFrame:
    """The iterations that ended with a batch solve, the ones with a graph error: not FbF (0), nor the levels
    that record 0 because they solve none (np-graph's tracklets and incremental association)."""
    return iterations[(iterations["iteration"] > 0) & (iterations["graph_error"] > 0)]


def iteration_curves(results: dict[str, MapResult], ate_by_iteration: dict[str, list[float]], path: Path) -> Path:
    """Figure 6: objects per iteration (log scale), graph error per iteration (FbF's, 0, and the batch solves', the
    first and last labelled with their inliers: the error sums over their factors) and, with ground truth, ATE per
    iteration."""
    n_panels = 3 if ate_by_iteration else 2
    fig, axes = plt.subplots(1, n_panels, figsize=(4.2 * n_panels, 3.4), squeeze=False)
    ax_n, ax_e = axes[0, 0], axes[0, 1]
    for i, (name, r) in enumerate(results.items()):
        if r.iterations is None:
            continue
        it = r.iterations
        ax_n.plot(it["iteration"], it["n_objects"], marker="o", color=f"C{i}", label=name)
        solved = solved_iterations(it)
        if len(solved):  # from FbF's graph, which its dead reckoning fits exactly (error 0), to each batch solve
            shown = pd.concat([it[it["iteration"] == 0], solved])
            ax_e.plot(shown["iteration"], shown["graph_error"], marker="o", color=f"C{i}", label=name)
            for row in (solved.iloc[0], solved.iloc[-1]) if len(solved) > 1 else (solved.iloc[0],):
                ax_e.annotate(f"{int(row['n_inliers'])} inliers", (float(row["iteration"]), float(row["graph_error"])),
                              textcoords="offset points", xytext=(4, 4), fontsize=7, color=f"C{i}")
        if name in ate_by_iteration:
            axes[0, 2].plot(range(len(ate_by_iteration[name])), ate_by_iteration[name], marker="o", color=f"C{i}",
                            label=name)
    ax_n.set_yscale("log")
    ax_n.set(title="objects per iteration", xlabel="iteration (0 = FbF)", ylabel="objects")
    ax_e.set(title="factor-graph error after the batch solve", xlabel="iteration (0 = FbF)", ylabel="0.5 Σ ‖r‖² over the factors")
    ax_e.margins(y=0.15)  # room for the inlier labels
    ax_e.set_xlim(ax_n.get_xlim())
    if ate_by_iteration:
        axes[0, 2].set(title="trajectory error per iteration", xlabel="iteration (0 = FbF)", ylabel="ATE RMSE [m]")
    for ax in axes.flat:
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def pick_frames(meas: pd.DataFrame, n: int = 4) -> list[int]:
    """`n` frames spread over the recording, each the one with the most boxes in its stretch."""
    counts = meas.groupby("frame").size()
    if counts.empty:
        return []
    frames = counts.index.to_numpy()
    out = []
    for chunk in np.array_split(frames, min(n, len(frames))):
        if len(chunk):
            out.append(int(counts.loc[chunk].idxmax()))
    return out


def association_frames(meas: pd.DataFrame, associations: pd.DataFrame, images: dict[int, np.ndarray], method: str,
                       path: Path) -> Path:
    """A few frames with their boxes, each coloured (and numbered) by the object the method associated it
    to; grey dashed: a box the method called false (object -1)."""
    obj = associations.set_index("det")["object"]
    frames = sorted(images)
    cols = min(len(frames), 2)
    rows = math.ceil(len(frames) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols, 4.8 * rows), squeeze=False)
    cmap = plt.get_cmap("tab20")
    for ax, k in zip(axes.ravel(), frames, strict=False):
        ax.imshow(images[k])
        for r in meas[meas["frame"] == k].itertuples():
            o = int(obj.get(r.det, -1))
            color = cmap(o % 20) if o >= 0 else "0.6"
            ax.add_patch(plt.Rectangle((r.x1, r.y1), r.x2 - r.x1, r.y2 - r.y1, fill=False, lw=2, color=color,
                                       ls="-" if o >= 0 else "--"))
            ax.text(r.x1 + 2, r.y1 + 12, f"{o if o >= 0 else 'false'} {r.label}", color="white", fontsize=7,
                    bbox={"facecolor": color, "alpha": 0.8, "pad": 1, "lw": 0})
        ax.set_title(f"frame {k}")
        ax.axis("off")
    for ax in axes.ravel()[len(frames):]:
        ax.axis("off")
    fig.suptitle(f"boxes by the {method} object they were associated to")
    fig.tight_layout()
    return _save(fig, path)

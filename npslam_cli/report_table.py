"""Readable rich tables for the end of every command."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from npslam_cli.artifacts import MapResult, MeasurementLog


def print_log_summary(console: Console, log: MeasurementLog, out: Path) -> None:
    m = log.measurements
    t = Table(title=f"measurement log → {out}")
    for c in ("frames", "detections", "classes", "planar", "true objects", "false positives"):
        t.add_column(c, justify="right")
    fps = int((m["gt_object"] < 0).sum()) if "gt_object" in m.columns else "-"
    t.add_row(str(len(log.odometry)), str(len(m)), str(len(log.dataset["classes"])), str(log.planar),
              str(len(log.gt_objects)) if log.gt_objects is not None else "-", str(fps))
    console.print(t)


def print_map_summary(console: Console, results: dict[str, MapResult], out: Path) -> None:
    t = Table(title=f"result → {out}")
    for c in ("method", "objects", "inliers", "iterations", "objects per iteration"):
        t.add_column(c, justify="right")
    for name, r in results.items():
        its = r.iterations
        path = " → ".join(str(v) for v in its["n_objects"]) if its is not None else "-"
        n_it = str(int(its["iteration"].max())) if its is not None else "-"
        t.add_row(name, str(len(r.objects)), str(int((r.associations["object"] >= 0).sum())), n_it, path)
    console.print(t)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.3f}"
    return str(v)


METRIC_COLUMNS = [("n_objects", "objects"), ("n_inliers", "inliers"), ("iterations", "iters"),
                  ("ate_rmse", "ATE [m]"), ("rpe_rmse", "RPE [m]"), ("matched", "matched"),
                  ("mean_matched_distance", "obj err [m]"), ("false_objects", "false"), ("missed_objects", "missed"),
                  ("class_accuracy", "class acc"), ("ari", "ARI"), ("mean_object_variance", "obj var [m²]")]


def print_metrics(console: Console, metrics: dict[str, dict[str, Any]], out: Path) -> None:
    t = Table(title=f"npslam → {out}")
    t.add_column("method")
    cols = [(k, h) for k, h in METRIC_COLUMNS if any(k in m for m in metrics.values())]
    for _, h in cols:
        t.add_column(h, justify="right")
    for name, m in metrics.items():
        t.add_row(name, *[_fmt(m.get(k)) for k, _ in cols])
    console.print(t)
    skipped = next(iter(metrics.values()), {}).get("skipped", {}) if metrics else {}
    for what, why in skipped.items():
        console.print(f"[dim]left out {what} metrics: {why}[/dim]")

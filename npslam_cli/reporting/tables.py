"""Readable rich tables for the end of every command."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from npslam_cli.io.artifacts import MapResult, MeasurementLog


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
    for name, r in results.items():
        if r.noise and r.noise.get("summary"):
            console.print(f"{name} {r.noise['summary']}", markup=False, highlight=False)


def _fit(widths: list[int], room: int) -> list[list[int]]:
    """Column indices (after the first, which every part repeats) in parts whose tables fit `room` characters:
    a column takes its widest cell plus 3 (padding and rule), the table 1 more for its right edge."""
    first = widths[0] + 4
    parts: list[list[int]] = [[]]
    used = first
    for i, w in enumerate(widths[1:], start=1):
        if parts[-1] and used + w + 3 > room:
            parts.append([])
            used = first
        parts[-1].append(i)
        used += w + 3
    return parts


def print_metrics(console: Console, metrics: dict[str, dict[str, Any]], out: Path,
                  skipped: dict[str, str] | None = None, columns: list[str] | None = None) -> None:
    """The report's metrics table, one row per method (only `columns`, when given: metric keys or headers), and
    what was left out and why. It fits the console's width without cutting a number: headers wrap at their words,
    numbers never wrap, and columns that do not fit go to a second table (the method column repeated)."""
    from rich.markup import escape

    from npslam_cli.reporting.pages import table_rows

    head, rows = table_rows(metrics, columns)
    widths = [max([len(r[i]) for r in rows] + [max(len(w) for w in head[i].split())]) for i in range(len(head))]
    parts = _fit(widths, console.width)
    for n, part in enumerate(parts):
        more = f" ({n + 1} of {len(parts)})" if len(parts) > 1 else ""
        t = Table(title=f"npslam → {out}{more}")
        for i in [0, *part]:  # headers wrapped here, at their words, to the column's width: rich needs to shrink nothing
            text = "\n".join(textwrap.wrap(head[i], widths[i], break_long_words=False))
            t.add_column(escape(text), justify="left" if i == 0 else "right", min_width=widths[i], no_wrap=True)
        for r in rows:
            t.add_row(*(r[i] for i in [0, *part]))
        console.print(t)
    for what, why in (skipped or {}).items():
        console.print(f"[dim]left out {what}: {why}[/dim]")
    for name, m in metrics.items():
        if "noise_meas_sigma" in m:
            console.print(f"{name} noise: centroids scatter {m['noise_meas_sigma']:.3g} m (the log says {m['stated_meas_sigma']:.3g}), "
                          f"odometry {m['noise_odom_sigma_xy']:.3g} m / {m['noise_odom_sigma_theta']:.3g} rad per step (the log "
                          f"says {m['stated_odom_sigma_xy']:.3g} / {m['stated_odom_sigma_theta']:.3g})", markup=False, highlight=False)


def print_ingest_summary(console: Console, summary: dict[str, Any], out: Path,
                         timing: dict[str, Any] | None = None) -> None:
    """detect-ingest's summary: frames, detections in, measurements out, dropped by reason (and with `timing`
    the detector's time per frame and the odometry's)."""
    t = Table(title=f"detect-ingest → {out}")
    for c in ("frames", "with detections", "detections in", "measurements out", "ground-truth frames", "odometry"):
        t.add_column(c, justify="right")
    t.add_row(str(summary["frames"]), str(summary["frames_with_detections"]), str(summary["detections_in"]),
              str(summary["measurements_out"]), str(summary["ground_truth_frames"]), str(summary["odometry"]))
    console.print(t)
    if summary["dropped"]:
        d = Table(title="dropped detections")
        d.add_column("reason")
        d.add_column("count", justify="right")
        for reason, n in summary["dropped"].items():
            d.add_row(reason, str(n))
        console.print(d)
    timing = timing or {}
    if "detector_ms_per_frame" in timing:
        d = timing["detector_ms_per_frame"]
        console.print(f"detector {summary.get('detector', '')}: {d['mean']:.1f} ms a frame (median {d['median']:.1f}, "
                      f"max {d['max']:.1f}; {d['frames']} frames, one core each)")
    if "odometry_s" in timing and summary.get("odometry") == "rgbd":
        console.print(f"RGB-D odometry: {timing['odometry_s']:.1f} s ({summary['frames'] / max(timing['odometry_s'], 1e-9):.1f} "
                      "frames/s)")
    if summary.get("odometry_failed_steps"):
        console.print(f"RGB-D odometry did not converge on {len(summary['odometry_failed_steps'])} step(s); "
                      f"{summary['odometry_fallback']} was used there")

"""Short text and HTML views of the artifacts for notebooks: counts, classes, frames and the first rows, never
whole tables (a log's `repr` was its DataFrames, ~5 KB)."""

from __future__ import annotations

import html
from typing import TYPE_CHECKING, Any

import pandas as pd

if TYPE_CHECKING:
    from npslam_cli.io.artifacts import MapResult, MeasurementLog

HEAD_ROWS = 5
MEASUREMENT_COLUMNS = ["det", "frame", "stamp", "label", "score", "x", "y", "z"]
OBJECT_COLUMNS = ["object", "label", "x", "y", "z", "n_measurements", "p_false"]


def _span(stamps: pd.Series) -> str:
    return f"{stamps.min():.3f} to {stamps.max():.3f} s" if len(stamps) else "-"


def log_facts(log: MeasurementLog) -> dict[str, Any]:
    """What a measurement log is, in a few numbers and names."""
    m = log.measurements
    facts: dict[str, Any] = {"frames": len(log.odometry), "measurements": len(m), "classes": list(log.dataset["classes"]),
                             "planar": log.planar, "frame_id": log.dataset.get("frame_id", "-"),
                             "time": _span(log.odometry["stamp"])}
    if log.gt_poses is not None:
        facts["ground-truth poses"] = len(log.gt_poses)
    if log.gt_objects is not None:
        facts["ground-truth objects"] = len(log.gt_objects)
    if log.source is not None:
        facts["source"] = str(log.source)
    return facts


def map_facts(result: MapResult) -> dict[str, Any]:
    """What a map is: method, objects and their classes, poses, inliers, iterations."""
    objs = result.objects
    facts: dict[str, Any] = {"method": result.method, "objects": len(objs), "poses": len(result.poses),
                             "inliers": int((result.associations["object"] >= 0).sum()),
                             "classes": dict(sorted(objs["label"].value_counts().items())) if len(objs) else {}}
    if result.iterations is not None:
        facts["iterations"] = int(result.iterations["iteration"].max())
    return facts


def _text(kind: str, facts: dict[str, Any]) -> str:
    inner = ", ".join(f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}" for k, v in facts.items())
    return f"{kind}({inner})"


def _html(kind: str, facts: dict[str, Any], table: pd.DataFrame, caption: str) -> str:
    def text(v: Any) -> str:
        if isinstance(v, dict):
            return ", ".join(f"{a}: {b}" for a, b in v.items())
        return ", ".join(map(str, v)) if isinstance(v, list) else str(v)

    rows = "".join(f"<tr><th style='text-align:left'>{html.escape(k)}</th><td style='text-align:left'>{html.escape(text(v))}"
                   "</td></tr>" for k, v in facts.items())
    head = table.head(HEAD_ROWS).to_html(index=False, float_format=lambda v: f"{v:.3f}", border=0)
    more = f"<p>{caption}: first {min(HEAD_ROWS, len(table))} of {len(table)} rows</p>"
    return f"<div><strong>{kind}</strong><table>{rows}</table>{more}{head}</div>"


def log_repr(log: MeasurementLog) -> str:
    return _text("MeasurementLog", log_facts(log))


def log_html(log: MeasurementLog) -> str:
    m = log.measurements
    return _html("MeasurementLog", log_facts(log), m[[c for c in MEASUREMENT_COLUMNS if c in m.columns]], "measurements")


def map_repr(result: MapResult) -> str:
    return _text("MapResult", map_facts(result))


def map_html(result: MapResult) -> str:
    o = result.objects
    return _html("MapResult", map_facts(result), o[[c for c in OBJECT_COLUMNS if c in o.columns]], "objects")

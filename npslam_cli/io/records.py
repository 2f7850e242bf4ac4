"""The in-memory artifacts: a measurement log (`MeasurementLog`) and a map (`MapResult`), as every stage
takes and returns them, with short text and HTML views for notebooks (never whole tables)."""

from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd


@dataclass
class MeasurementLog:
    """What `simulate` and `detect-ingest` write and every later stage reads."""

    measurements: pd.DataFrame
    odometry: pd.DataFrame
    dataset: dict[str, Any]
    gt_poses: pd.DataFrame | None = None
    gt_objects: pd.DataFrame | None = None
    source: Path | None = field(default=None, compare=False)

    def __repr__(self) -> str:  # counts and names, not the DataFrames (the views below)
        return log_repr(self)

    def _repr_html_(self) -> str:
        return log_html(self)

    @property
    def planar(self) -> bool:
        return bool(self.dataset["planar"])

    @property
    def has_gt_objects(self) -> bool:
        m = self.measurements
        return "gt_object" in m.columns and self.gt_objects is not None


@dataclass
class MapResult:
    """What `fbf-init` and `optimize` write: a trajectory, objects and the association."""

    poses: pd.DataFrame
    objects: pd.DataFrame
    associations: pd.DataFrame
    iterations: pd.DataFrame | None = None
    iteration_associations: pd.DataFrame | None = None
    iteration_objects: pd.DataFrame | None = None
    method: str = "ol"
    iteration_poses: pd.DataFrame | None = None
    timing: dict[str, Any] | None = None  # wall seconds per part and per iteration (timing.json, never hashed)
    noise: dict[str, Any] | None = None  # the noise the method estimated, beside the stated (noise.json; np-graph)
    log_digest: str | None = None  # the API's: `log_digest` of the in-memory log it was made from (a folder: its manifest)
    notes: dict[str, Any] | None = None  # what the solver had to do to go on (solver_notes.json; core.optimize.held_notes)
    config: dict[str, Any] | None = field(default=None, compare=False)  # the API's optimize section, for npslam.save

    def __repr__(self) -> str:  # method and counts, not the DataFrames (the views below)
        return map_repr(self)

    def _repr_html_(self) -> str:
        return map_html(self)


# -- the views (a log's `repr` was its DataFrames, ~5 KB) ----------------------------------------------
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

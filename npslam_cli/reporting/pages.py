"""`npslam report`: metrics, the paper's figures, report.html / report.md and map.mcap from runs."""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import NpslamConfig
from npslam_cli.io.artifacts import MapResult, MeasurementLog
from npslam_cli.reporting.figure_set import FIGURE_NOTES, FIGURES, draw_figures
from npslam_cli.reporting.runs import (  # noqa: F401 (public paths: npslam_cli.reporting.pages)
    Report,
    collect_runs,
    fbf_init_of,
    map_folders,
    recorded_logs,
)

COLUMNS = [("n_objects", "objects"), ("n_inliers", "inliers"), ("iterations", "iters"),
           ("ate_rmse", "ATE [m]"), ("ate_rot_rmse", "ATE rot [°]"), ("ate_poses", "ATE poses"), ("rpe_rmse", "RPE [m]"),
           ("rpe_rot_rmse", "RPE rot [°]"), ("aligned", "aligned"),
           ("matched", "matched"), ("mean_matched_distance", "obj err [m]"), ("false_objects", "false"),
           ("missed_objects", "missed"), ("count_error", "count err"), ("class_accuracy", "class acc"),
           ("ari", "ARI"), ("nmi", "NMI"), ("purity", "purity"), ("mean_object_variance", "obj var [m²]")]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def rpe_setting(metrics: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """The RPE's step, {"delta": 10, "unit": "frames"} (report.rpe_delta, report.rpe_unit), or None when no
    method has a trajectory error."""
    m = next((m for m in metrics.values() if "rpe_delta" in m), None)
    return None if m is None else {"delta": m["rpe_delta"], "unit": m["rpe_unit"]}


def rpe_text(setting: dict[str, Any]) -> str:
    """`Δ = 10 frames`: the RPE's step for headers and captions."""
    return f"Δ = {setting['delta']:g} {setting['unit']}"


def pick_columns(names: list[str] | None) -> list[tuple[str, str]]:
    """The table's columns named by `names` (metric keys of metrics.json, e.g. ate_rmse, or headers, e.g. "ATE [m]",
    either case), in the order given; every column for None. InputError-free: a ConfigError lists the names."""
    if names is None:
        return list(COLUMNS)
    from npslam_cli.errors import ConfigError

    by_name = {**{k.lower(): (k, h) for k, h in COLUMNS}, **{h.lower(): (k, h) for k, h in COLUMNS}}
    unknown = [n for n in names if n.strip().lower() not in by_name]
    if unknown:
        raise ConfigError(f"--columns: {', '.join(unknown)}: not a column (the columns: {', '.join(k for k, _ in COLUMNS)})")
    return [by_name[n.strip().lower()] for n in names]


def table_rows(metrics: dict[str, dict[str, Any]], columns: list[str] | None = None) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the metrics table (only the columns some method has, of `columns` when given: see
    `pick_columns`; the RPE's header names its step)."""
    cols = [(k, h) for k, h in pick_columns(columns) if any(k in m for m in metrics.values())]
    rpe = rpe_setting(metrics)
    heads = [f"{h} ({rpe_text(rpe)})" if k == "rpe_rmse" and rpe is not None else h for k, h in cols]
    return ["method"] + heads, [[name] + [_fmt(m.get(k)) for k, _ in cols] for name, m in metrics.items()]


def _rpe_sentence(metrics: dict[str, dict[str, Any]]) -> str | None:
    rpe = rpe_setting(metrics)
    if rpe is None or not any("rpe_rmse" in m for m in metrics.values()):
        return None
    return (f"RPE: RMSE of the translation error between pose pairs {rpe['delta']:g} {rpe['unit']} apart "
            f"(report.rpe_delta = {rpe['delta']:g}, report.rpe_unit = {rpe['unit']}; evo's RPE).")


def json_safe(value: Any) -> Any:
    """`value` with every NaN or infinite float as None (JSON has no NaN: metrics.json writes null)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _span(solved: pd.DataFrame, col: str, fmt: str = "d") -> str:
    """A column's value at the first and the last of `solved` ("15 → 15"), or at the only one."""
    vals = [int(v) if fmt == "d" else float(v) for v in (solved[col].iloc[0], solved[col].iloc[-1])]
    first, last = (format(v, fmt) for v in vals)
    return first if len(solved) == 1 else f"{first} → {last}"


def graph_error_lines(results: dict[str, MapResult]) -> list[str]:
    """One sentence per method that iterates: its batch-solved iterations' inliers, objects and graph error, first
    to last, so the reader sees the error grow with the factors in the graph (the text beside Figure 6)."""
    from npslam_cli.reporting.figures import solved_iterations

    lines = []
    for name, r in results.items():
        if r.iterations is None or len(r.iterations) <= 2:
            continue
        s = solved_iterations(r.iterations)
        if not len(s):
            continue
        first, last = int(s["iteration"].iloc[0]), int(s["iteration"].iloc[-1])
        its = f"iteration {first}" if len(s) == 1 else f"iterations {first}–{last}"
        lines.append(f"{name}, {its}: inliers {_span(s, 'n_inliers')} of {len(r.associations)} measurements, "
                     f"objects {_span(s, 'n_objects')} (FbF: {int(r.iterations['n_objects'].iloc[0])}), graph error "
                     f"{_span(s, 'graph_error', '.4g')}.")
    return lines


def noise_lines(results: dict[str, MapResult]) -> list[str]:
    """Per method that estimated its noise (np-graph): what it found beside what the log states."""
    return [f"{name}: {r.noise['summary']}" for name, r in results.items() if r.noise and r.noise.get("summary")]


def markdown(rep: Report) -> str:
    """report.md: the same tables as the HTML page, figures linked."""
    head, rows = table_rows(rep.metrics)
    out = ["# npslam report", "", f"Log: {rep.log.dataset.get('source', '-')}, {len(rep.log.odometry)} frames, "
           f"{len(rep.log.measurements)} detections, {len(rep.log.dataset['classes'])} classes, "
           f"{'planar' if rep.log.planar else '3D'}.", "",
           "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    rpe = _rpe_sentence(rep.metrics)
    out += ["", rpe] if rpe else []
    out += ["", "## Noise", ""] + [f"- {line}" for line in noise_lines(rep.results)] if noise_lines(rep.results) else []
    out += ["", "## Objects per iteration", ""]
    for name, r in rep.results.items():
        if r.iterations is not None:
            out.append(f"- {name}: " + " → ".join(str(v) for v in r.iterations["n_objects"]))
    if rep.skipped:
        out += ["", "## Left out", ""] + [f"- {what}: {why}" for what, why in rep.skipped.items()]
    out += ["", "## Figures", ""]
    for f in rep.figures:
        if f == "iteration_curves.png" and graph_error_lines(rep.results):
            out += ["Graph error over the iterations (Figure 6): " + " ".join(graph_error_lines(rep.results)), ""]
        out += [f"![{FIGURES[f]}](figures/{f})", ""] + ([FIGURE_NOTES[f], ""] if f in FIGURE_NOTES else [])
    while out[-1] == "":
        out.pop()
    return "\n".join(out) + "\n"


CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;font-size:0.9em}th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}th{background:#f0f0f0}img{max-width:100%;border:1px solid #eee}
figure{margin:1.5em 0}figcaption{color:#555;font-size:0.9em}"""


def html_page(rep: Report, figure_dir: Path) -> str:
    """report.html: one self-contained page, the figures embedded as data URIs."""
    head, rows = table_rows(rep.metrics)
    e = html.escape
    parts = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'><title>npslam report</title>",
             f"<style>{CSS}</style></head><body>", "<h1>npslam report</h1>",
             f"<p>Log: {e(str(rep.log.dataset.get('source', '-')))}; {len(rep.log.odometry)} frames, "
             f"{len(rep.log.measurements)} detections, {len(rep.log.dataset['classes'])} classes "
             f"({e(', '.join(rep.log.dataset['classes']))}), {'planar' if rep.log.planar else '3D'}.</p>",
             "<h2>Metrics</h2><table><tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>"]
    parts += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows]
    parts.append("</table>")
    rpe = _rpe_sentence(rep.metrics)
    if rpe:
        parts.append(f"<p>{e(rpe)}</p>")
    if noise_lines(rep.results):
        parts.append("<h2>Noise</h2><ul>" + "".join(f"<li>{e(line)}</li>" for line in noise_lines(rep.results)) + "</ul>")
    its = [(n, r) for n, r in rep.results.items() if r.iterations is not None]
    if its:
        parts.append("<h2>Objects per iteration</h2><ul>")
        parts += [f"<li>{e(n)}: {' → '.join(str(v) for v in r.iterations['n_objects'])}</li>" for n, r in its
                  if r.iterations is not None]
        parts.append("</ul>")
    if rep.skipped:
        parts.append("<h2>Left out</h2><ul>")
        parts += [f"<li>{e(what)}: {e(why)}</li>" for what, why in rep.skipped.items()]
        parts.append("</ul>")
    parts.append("<h2>Figures</h2>")
    for f in rep.figures:
        if f == "iteration_curves.png" and graph_error_lines(rep.results):
            parts.append("<p id='graph-error'>Graph error over the iterations (Figure 6): "
                         + " ".join(e(line) for line in graph_error_lines(rep.results)) + "</p>")
        data = base64.b64encode((figure_dir / f).read_bytes()).decode()
        parts.append(f"<figure id='{e(f)}'><img alt='{e(f)}' src='data:image/png;base64,{data}'>"
                     f"<figcaption>{e(FIGURES[f])} (figures/{e(f)})"
                     + (f"<br>{e(FIGURE_NOTES[f])}" if f in FIGURE_NOTES else "") + "</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def build_report(cfg: NpslamConfig, log: MeasurementLog, results: dict[str, MapResult], folder: Path,
                 fbf: MapResult | None = None, viewer: bool = True) -> Report:
    """Metrics, figures, pages and map.mcap for `results` (all on `log`), written into `folder` (`fbf`: the
    fbf-init output for Figure 2, when it is not among the results; `viewer`: with map.mcap)."""
    from npslam_cli.io.mcap import write_report_mcap
    from npslam_cli.reporting.metrics import alignment, evaluate

    metrics = {n: evaluate(r, log, cfg.report.match_gate, cfg.report.rpe_delta, cfg.report.align, cfg.report.rpe_unit)
               for n, r in results.items()}
    skipped = dict(next(iter(metrics.values()))["skipped"]) if metrics else {}
    skipped = {f"{k} metrics": v for k, v in skipped.items()}
    for m in metrics.values():
        m.pop("skipped", None)
    drawn, fig_skipped = draw_figures(log, results, metrics, folder / "figures", cfg.report.align, fbf)
    metrics = json_safe(metrics)  # NaN (a metric with nothing to average) is None from here on: null in JSON
    rep = Report(log, results, metrics, drawn, {**skipped, **fig_skipped})
    saved = {"methods": metrics, "skipped": rep.skipped, "figures": drawn,
             "rpe": {"delta": cfg.report.rpe_delta, "unit": cfg.report.rpe_unit}}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.json").write_text(json.dumps(json_safe(saved), indent=2, sort_keys=True, allow_nan=False) + "\n")
    (folder / "report.md").write_text(markdown(rep))
    (folder / "report.html").write_text(html_page(rep, folder / "figures"))
    # each method's ground truth tied to map by the alignment its metrics used
    aligned = {n: alignment(r.poses, log.gt_poses, cfg.report.align, log.planar)[1] if log.gt_poses is not None else None
               for n, r in results.items()}
    if viewer:
        write_report_mcap(results, log, folder / "map.mcap", aligned)
    if log.gt_poses is not None:
        from npslam_cli.reporting.evo_results import write_evo

        write_evo(results, log.gt_poses, aligned, cfg.report, folder / "evo")
    return rep

"""`npslam report`: metrics, the paper's figures, report.html / report.md and map.mcap from runs.

A run is an `optimize` output, an `fbf-init` output, or an `npslam run` folder (which stands
for every method inside it). All runs must come from the same measurement log.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.config import METHOD_NAMES, NpslamConfig
from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import MapResult, MeasurementLog, read_json, read_map
from npslam_cli.stage import read_manifest, resolve_recorded

FIGURES = {
    "ground_truth.png": "Figure 1: the ground-truth scene",
    "fbf_init.png": "Figure 2: the frame-by-frame initialization",
    "iterations.png": "Figure 3: np-graph after each iteration",
    "methods.png": "Figure 4: the methods on one scene",
    "errors.png": "Figure 5: errors per method",
    "iteration_curves.png": "Figure 6: objects, graph error and ATE per iteration",
    "association_frames.png": "Figure 7: frames of the recording, each box coloured by the object it was associated to",
}
# a sentence under a figure's caption, read with it
FIGURE_NOTES = {
    "iteration_curves.png": "The graph error is 0.5 Σ‖r‖² summed over the factors in the graph after the batch solve. "
                            "The graph error rises over the iterations because more measurements enter the graph: fewer "
                            "are outliers, so more measurement factors add their squared residuals to the sum; and as "
                            "objects merge, each object is a compromise between many detections instead of sitting "
                            "exactly on one (the FbF graph, one object per detection on the dead reckoning, fits every "
                            "factor exactly: error 0). A larger sum over more "
                            "factors is not divergence: the trajectory error (ATE, right) is what says whether the map "
                            "got better. Iterations without a batch solve (np-graph's tracklets, 1, and incremental "
                            "association, 2) have no point.",
}

COLUMNS = [("n_objects", "objects"), ("n_inliers", "inliers"), ("iterations", "iters"),
           ("ate_rmse", "ATE [m]"), ("ate_rot_rmse", "ATE rot [°]"), ("ate_poses", "ATE poses"), ("rpe_rmse", "RPE [m]"),
           ("rpe_rot_rmse", "RPE rot [°]"), ("aligned", "aligned"),
           ("matched", "matched"), ("mean_matched_distance", "obj err [m]"), ("false_objects", "false"),
           ("missed_objects", "missed"), ("count_error", "count err"), ("class_accuracy", "class acc"),
           ("ari", "ARI"), ("nmi", "NMI"), ("purity", "purity"), ("mean_object_variance", "obj var [m²]")]


@dataclass
class Report:
    """What `report` computed and wrote."""

    log: MeasurementLog
    results: dict[str, MapResult]
    metrics: dict[str, dict[str, Any]]
    figures: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)


def _stage_of(folder: Path) -> dict[str, Any]:
    manifest = folder / "manifest.json"
    if not manifest.exists():
        raise InputError(folder, "no manifest.json (expected an npslam optimize, fbf-init or run output)")
    return read_json(manifest, "manifest")


def collect_runs(paths: list[Path]) -> tuple[dict[str, MapResult], Path | None]:
    """The map results named by method (folder name added on a clash), and the log they share."""
    found: list[tuple[str, Path]] = []
    for p in map(Path, paths):
        meta = _stage_of(p)
        if meta["stage"] == "run":
            subs = sorted(p.glob("optimize-*"))
            if not subs:
                raise InputError(p, "an npslam run folder without optimize-* results")
            named = [(str(_stage_of(s)["config"]["optimize"]["method"]), s) for s in subs]
            order = list(METHOD_NAMES)
            found += sorted(named, key=lambda ns: order.index(ns[0]) if ns[0] in order else len(order))
        elif meta["stage"] == "optimize":
            found.append((str(meta["config"]["optimize"]["method"]), p))
        elif meta["stage"] == "fbf-init":
            found.append(("fbf", p))
        else:
            raise InputError(p, f"a {meta['stage']} output, not a run (pass optimize, fbf-init or run outputs)")
    results: dict[str, MapResult] = {}
    logs: set[str] = set()
    for name, folder in found:
        key = name if name not in results else f"{name} ({folder.name})"
        results[key] = read_map(folder)
        log = _stage_of(folder).get("log")
        if log is not None:
            logs.add(str(resolve_recorded(str(log), folder).resolve()))
    if len(logs) > 1:
        raise InputError(paths[0], f"the runs come from different logs ({', '.join(sorted(logs))}): report one log at a time")
    return results, Path(logs.pop()) if logs else None


def map_folders(runs: list[Path]) -> list[Path]:
    """The map folders `report` reads: each run, a `run` folder standing for its optimize-* results."""
    out: list[Path] = []
    for p in runs:
        meta = read_manifest(p) if Path(p).is_dir() else None
        out += sorted(Path(p).glob("optimize-*")) if meta is not None and meta["stage"] == "run" else [Path(p)]
    return out


def recorded_logs(folders: list[Path]) -> list[Path]:
    """The measurement logs these map folders' manifests name."""
    logs = []
    for f in folders:
        meta = read_manifest(f) if f.is_dir() else None
        if meta is not None and "log" in meta:
            logs.append(resolve_recorded(str(meta["log"]), f))
    return logs


def _manifest(folder: Path) -> dict[str, Any] | None:
    """A folder's manifest, or None when it has none or an unreadable one (`collect_runs` says why, for a run)."""
    try:
        return read_manifest(folder) if folder.is_dir() else None
    except InputError:
        return None


def fbf_init_of(folders: list[Path]) -> Path | None:
    """The fbf-init output among these map folders, else the one the first optimize output started from (a
    folder among its manifest's inputs) if it is still there."""
    metas = [(f, _manifest(f)) for f in folders]
    for f, meta in metas:
        if meta is not None and meta["stage"] == "fbf-init":
            return f
    for f, meta in metas:
        if meta is None or meta["stage"] != "optimize":
            continue
        for parent in dict.fromkeys(resolve_recorded(str(k), f).parent for k in meta["inputs"]):
            init = _manifest(parent)
            if init is not None and init["stage"] == "fbf-init":
                return parent
    return None


def _ate_by_iteration(result: MapResult, log: MeasurementLog) -> list[float]:
    from npslam_cli.reporting.metrics import trajectory_errors

    assert result.iteration_poses is not None and log.gt_poses is not None
    return [float(trajectory_errors(poses, log.gt_poses, planar=log.planar)["ate_rmse"])
            for _, poses in result.iteration_poses.groupby("iteration")]


def _transform_poses(df: pd.DataFrame, T: np.ndarray) -> pd.DataFrame:
    from npslam_cli.core.geometry import POSE_COLUMNS, from_matrices, to_matrices

    out = df.copy()
    out[POSE_COLUMNS] = from_matrices(T[None] @ to_matrices(df[POSE_COLUMNS].to_numpy(dtype=float)))
    return out


def _transform_points(df: pd.DataFrame, T: np.ndarray) -> pd.DataFrame:
    out = df.copy()
    out[["x", "y", "z"]] = df[["x", "y", "z"]].to_numpy(dtype=float) @ T[:3, :3].T + T[:3, 3]
    return out


def aligned(result: MapResult, log: MeasurementLog, align: str = "always") -> tuple[MapResult, str]:
    """The result in the ground truth's frame (evo's alignment, as for the ATE; see metrics.alignment)."""
    from npslam_cli.reporting.metrics import alignment

    if log.gt_poses is None:
        return result, "none"
    kind, T = alignment(result.poses, log.gt_poses, align, log.planar)
    if T is None:
        return result, kind
    return dataclasses.replace(
        result, poses=_transform_poses(result.poses, T), objects=_transform_points(result.objects, T),
        iteration_objects=None if result.iteration_objects is None else _transform_points(result.iteration_objects, T),
        iteration_poses=None if result.iteration_poses is None else _transform_poses(result.iteration_poses, T)), kind


def fbf_map(results: dict[str, MapResult], fbf: MapResult | None = None) -> MapResult | None:
    """The frame-by-frame map Figure 2 shows: the fbf-init output given, else a run of it, else ol (the
    same map: dead reckoning, one object per detection). Never computed here: report runs no solver."""
    return fbf if fbf is not None else results.get("fbf") or results.get("ol")


def draw_figures(log: MeasurementLog, results: dict[str, MapResult], metrics: dict[str, dict[str, Any]],
                 folder: Path, align: str = "always", fbf: MapResult | None = None) -> tuple[list[str], dict[str, str]]:
    """Every figure the runs allow, into `folder`; the names drawn and, for the rest, why not (`fbf`: the
    fbf-init output the runs started from, see `fbf_map`)."""
    from npslam_cli.reporting import figures

    folder.mkdir(parents=True, exist_ok=True)
    drawn: list[str] = []
    skipped: dict[str, str] = {}
    init = fbf_map(results, fbf)
    results = {n: aligned(r, log, align)[0] for n, r in results.items()}
    if log.gt_poses is not None:
        figures.ground_truth_scene(log, folder / "ground_truth.png")
        drawn.append("ground_truth.png")
    else:
        skipped["ground_truth.png"] = "the log has no ground-truth poses"
    if init is not None:
        figures.fbf_scene(log, aligned(init, log, align)[0], folder / "fbf_init.png")
        drawn.append("fbf_init.png")
    else:
        skipped["fbf_init.png"] = "no fbf-init output: pass it among the runs (npslam report FBF RUN ...)"
    iterative = {n: r for n, r in results.items() if r.iterations is not None and len(r.iterations) > 2}
    if iterative:
        name = "np-graph" if "np-graph" in iterative else next(iter(iterative))
        figures.iteration_scenes(log, iterative[name], folder / "iterations.png")
        drawn.append("iterations.png")
    else:
        skipped["iterations.png"] = "no run iterates (np-graph does)"
    figures.methods_scenes(log, results, folder / "methods.png")
    drawn.append("methods.png")
    if figures.error_bars(metrics, folder / "errors.png") is not None:
        drawn.append("errors.png")
    else:
        skipped["errors.png"] = "no error metric is available"
    ate = {}
    if log.gt_poses is not None:
        ate = {n: _ate_by_iteration(r, log) for n, r in iterative.items() if r.iteration_poses is not None}
    if iterative:
        figures.iteration_curves(iterative, ate, folder / "iteration_curves.png")
        drawn.append("iteration_curves.png")
    else:
        skipped["iteration_curves.png"] = "no run iterates (np-graph does)"
    why = _association_frames(log, results, folder / "association_frames.png")
    if why is None:
        drawn.append("association_frames.png")
    else:
        skipped["association_frames.png"] = why
    return drawn, skipped


def _association_frames(log: MeasurementLog, results: dict[str, MapResult], path: Path) -> str | None:
    """Figure `association_frames.png` from the recording's own images; None when drawn, else why not."""
    from npslam_cli.config import IngestConfig
    from npslam_cli.errors import NpslamError
    from npslam_cli.reporting import figures
    from npslam_cli.sources.ingest import read_recording

    meas = log.measurements
    if not {"x1", "y1", "x2", "y2"} <= set(meas.columns):
        return "the measurements have no image boxes (a simulation)"
    source = log.dataset.get("source")
    if not source or not Path(source).is_dir():
        return "the log's recording folder (dataset.json source) is not there"
    name = "np-graph" if "np-graph" in results else next(iter(results))
    try:  # a detector placeholder: the frames are wanted, not a detection log
        rec = read_recording(Path(source), IngestConfig(detector="-"))
    except NpslamError as exc:
        return f"the recording does not read ({exc})"
    images = {}
    for k in figures.pick_frames(meas):
        rgb = rec.frames[k].load_rgb() if k < len(rec.frames) else None
        if rgb is not None:
            images[k] = rgb
    if not images:
        return "no frame image decodes"
    figures.association_frames(meas, results[name].associations, images, name, path)
    return None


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

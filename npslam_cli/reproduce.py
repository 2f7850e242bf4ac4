"""`make reproduce-sim` and `make reproduce-paper`: every method over seeds, per-preset tables and
acceptance summaries (one process per core).

python -m npslam_cli.reproduce sim   --out runs/reproduce-sim   [--seeds 0-9] [--presets paper,hard,aliasing,tiles]
python -m npslam_cli.reproduce paper --out runs/reproduce-paper [--seeds 0-9] [--reports 0-2]
(both take --methods ol,r-slam,...; `paper` runs the authors' simulation, preset mu2016, and
--reports writes a full pipeline run with report.html for those seeds)
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from rich.console import Console
from rich.progress import track
from rich.table import Table

from npslam_cli.config import NpslamConfig, OptimizeConfig, ReportConfig, SimulateConfig
from npslam_cli.metrics import evaluate
from npslam_cli.optimize import METHOD_ORDER, optimize
from npslam_cli.simulate import simulate

METHODS = METHOD_ORDER
PRESETS = ("paper", "hard", "aliasing", "tiles")
# tiles: K = 10 copies of the scene (150 objects). nn and r-slam stay in: on tiles seed 0 (8418 detections)
# nn took 18 s and r-slam 1 s, against np-graph 22 s, oracle 17 s and mu2016 90 s (five batch solves).
PRESET_OPTIONS: dict[str, dict[str, Any]] = {"tiles": {"tiles": 10}}

Row = dict[str, Any]
Check = Callable[[dict[str, Row], str], bool]


def sim_config(preset: str, seed: int) -> SimulateConfig:
    """The simulation of a preset and seed (validated at run time: presets are added beside this)."""
    return SimulateConfig.model_validate({"preset": preset, "seed": seed, **PRESET_OPTIONS.get(preset, {})})


def _one(job: tuple[str, int, tuple[str, ...]]) -> list[Row]:
    preset, seed, methods = job
    log = simulate(sim_config(preset, seed))
    gate = ReportConfig().match_gate
    rows = []
    for m in methods:
        if m == "oracle" and "gt_object" not in log.measurements.columns:
            continue
        t0 = time.perf_counter()
        res = optimize(log, log.odometry, OptimizeConfig(method=m))
        seconds = time.perf_counter() - t0
        met = evaluate(res, log, gate=gate)
        rows.append({"preset": preset, "seed": seed, "method": m, "n_detections": len(log.measurements), "seconds": seconds,
                     **{k: v for k, v in met.items() if k != "skipped"}})
    return rows


def _report(job: tuple[int, Path, tuple[str, ...]]) -> str:
    """A full pipeline run (log, fbf, every method, report.html) of the authors' simulation for one seed."""
    from npslam_cli import pipeline

    seed, out, methods = job
    cfg = NpslamConfig(simulate=sim_config("mu2016", seed))
    log_dir = out / "logs" / f"seed{seed}"
    pipeline.simulate(cfg, log_dir, force=True)
    pipeline.run(cfg, out / f"seed{seed}", log_dir=log_dir, methods=methods, force=True)
    return str(out / f"seed{seed}" / "report" / "report.html")


def reproduce(seeds: list[int], presets: tuple[str, ...], methods: tuple[str, ...] = METHODS,
              workers: int | None = None, reports: tuple[tuple[int, Path, tuple[str, ...]], ...] = ()) -> dict[str, Any]:
    """Metrics of every method on every preset and seed, one process per core, rows in job order
    (the tiles jobs, the longest, start first); `reports` also writes full runs (`_report`)."""
    jobs = [(p, s, methods) for p in presets for s in seeds]
    order = sorted(range(len(jobs)), key=lambda n: jobs[n][0] != "tiles")
    per_job: dict[int, list[Row]] = {}
    written: list[str] = []
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
        futs: dict[Future[Any], int] = {pool.submit(_one, jobs[n]): n for n in order}
        futs.update({pool.submit(_report, r): -1 for r in reports})
        for f in track(as_completed(futs), total=len(futs), description="reproduce", transient=True):
            if futs[f] < 0:
                written.append(f.result())
            else:
                per_job[futs[f]] = f.result()
    return {"rows": [r for n in range(len(jobs)) for r in per_job[n]], "reports": sorted(written)}


def _ate_within(other: str, factor: float) -> Check:
    return lambda rs, m: other in rs and rs[m]["ate_rmse"] <= factor * rs[other]["ate_rmse"]


def _count_within(tol: Callable[[int], float]) -> Check:
    return lambda rs, m: abs(rs[m]["n_objects"] - rs[m]["n_true"]) <= tol(rs[m]["n_true"])


def _matched_at_least(frac: float) -> Check:
    return lambda rs, m: rs[m]["matched"] >= frac * rs[m]["n_true"]


_PAPER: list[tuple[str, Check]] = [
    ("n_objects == truth", _count_within(lambda n: 0)),
    ("matched == truth", _matched_at_least(1.0)),
    ("ATE <= 1.02 x oracle", _ate_within("oracle", 1.02)),
]
CRITERIA: dict[str, list[tuple[str, Check]]] = {
    "paper": _PAPER,
    "mu2016": _PAPER,
    "hard": [("|n_objects - truth| <= 1", _count_within(lambda n: 1))],
    "aliasing": [("|n_objects - truth| <= 2", _count_within(lambda n: 2)), ("matched >= 0.9 x truth", _matched_at_least(0.9)),
                 ("ATE <= 1.5 x oracle", _ate_within("oracle", 1.5)), ("ATE <= ol", _ate_within("ol", 1.0))],
    "tiles": [("|n_objects - truth| <= 2% truth", _count_within(lambda n: 0.02 * n)),
              ("matched >= 0.98 x truth", _matched_at_least(0.98)), ("ATE <= 1.5 x oracle", _ate_within("oracle", 1.5))],
}


def summary(rows: list[Row], preset: str) -> dict[str, Any]:
    """Per criterion, the seeds that pass it: for np-graph (the acceptance) and mu2016 (the published rules)."""
    seeds = sorted({r["seed"] for r in rows if r["preset"] == preset})
    by = {s: {r["method"]: r for r in rows if r["preset"] == preset and r["seed"] == s} for s in seeds}
    out: dict[str, Any] = {"seeds": len(seeds), "truth": sorted({r["n_true"] for rs in by.values() for r in rs.values()})}
    for m in ("np-graph", "mu2016"):
        if all(m in rs for rs in by.values()) and seeds:
            out[m] = {name: sum(bool(ok(by[s], m)) for s in seeds) for name, ok in CRITERIA.get(preset, [])}
    if "np-graph" in out:
        out["accepted"] = all(v == len(seeds) for v in out["np-graph"].values())
        out["np_graph_iterations"] = {s: by[s]["np-graph"]["iterations"] for s in seeds}
    if seeds and all({"np-graph", "r-slam", "ol"} <= set(rs) for rs in by.values()):
        out["ate_np_lt_rslam_lt_ol"] = sum(
            by[s]["np-graph"]["ate_rmse"] < by[s]["r-slam"]["ate_rmse"] < by[s]["ol"]["ate_rmse"] for s in seeds)
    if seeds and all("ol" in rs for rs in by.values()):
        out["ol_objects_equal_detections"] = sum(by[s]["ol"]["n_objects"] == by[s]["ol"]["n_detections"] for s in seeds)
    return out


def print_tables(console: Console, result: dict[str, Any], presets: tuple[str, ...], methods: tuple[str, ...]) -> None:
    """Per preset: ATE / objects / matched per method and seed, np-graph's iterations, then the summary."""
    for preset in presets:
        rows = [r for r in result["rows"] if r["preset"] == preset]
        shown = [m for m in methods if any(r["method"] == m for r in rows)]
        t = Table(title=f"preset {preset}: ATE RMSE (m) / objects / matched per method and seed")
        for col in ["seed", "dets", "truth", *shown] + (["np-graph iters"] if "np-graph" in shown else []):
            t.add_column(col, justify="right")
        for s in sorted({r["seed"] for r in rows}):
            rs = {r["method"]: r for r in rows if r["seed"] == s}
            any_r = next(iter(rs.values()))
            cells = [f"{rs[m]['ate_rmse']:.3f} / {rs[m]['n_objects']} / {rs[m].get('matched', '-')}" if m in rs else "-"
                     for m in shown]
            its = [str(rs["np-graph"]["iterations"])] if "np-graph" in shown and "np-graph" in rs else []
            t.add_row(str(s), str(any_r["n_detections"]), str(any_r.get("n_true", "-")), *cells, *its)
        console.print(t)
        summ = result[f"summary_{preset}"] = summary(result["rows"], preset)
        judged = [m for m in ("np-graph", "mu2016") if m in summ]
        if judged and CRITERIA.get(preset):
            verdict = "" if "np-graph" not in summ else ", np-graph " + ("accepted" if summ["accepted"] else "NOT accepted")
            a = Table(title=f"{preset}: seeds passing (of {summ['seeds']}){verdict}")
            for col in ["criterion", *judged]:
                a.add_column(col, justify="right")
            for name, _ in CRITERIA[preset]:
                a.add_row(name, *[str(summ[m][name]) for m in judged])
            console.print(a)
        console.print(f"summary {preset}: " + ", ".join(f"{k}={v}" for k, v in summ.items() if k not in judged))


def _seeds(text: str) -> list[int]:
    """'0-9', '3' or '0,2,5'."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["sim", "paper"])
    ap.add_argument("--out", type=Path, default=None, help="default runs/reproduce-<what>")
    ap.add_argument("--seeds", default="0-9", help="0-9, 3 or 0,2,5")
    ap.add_argument("--presets", default=",".join(PRESETS), help="sim only: comma-separated presets")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods")
    ap.add_argument("--reports", default="", help="paper only: seeds that also get a full run with report.html")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    a = ap.parse_args(argv)
    out = a.out or Path(f"runs/reproduce-{a.what}")
    seeds = _seeds(a.seeds)
    methods = tuple(m.strip() for m in a.methods.split(",") if m.strip())
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        ap.error(f"unknown methods {unknown} (known: {', '.join(METHODS)})")
    presets = ("mu2016",) if a.what == "paper" else tuple(p.strip() for p in a.presets.split(",") if p.strip())
    for p in presets:
        try:
            sim_config(p, seeds[0])
        except ValidationError as exc:
            ap.error(f"preset {p!r} is not available: {exc.errors()[0]['msg']}")
    reports = tuple((s, out, METHODS) for s in _seeds(a.reports)) if a.what == "paper" and a.reports else ()
    result = reproduce(seeds, presets, methods, a.workers, reports)
    console = Console(width=220)
    print_tables(console, result, presets, methods)
    for path in result["reports"]:
        console.print(f"report {path}")
    out.mkdir(parents=True, exist_ok=True)
    name = out / f"reproduce-{a.what}.json"
    name.write_text(json.dumps(result, indent=2, default=float) + "\n")
    console.print(f"written {name}")


if __name__ == "__main__":
    main()

"""`npslam reproduce` (`make reproduce-sim`, `make reproduce-paper`): every method over seeds, per-preset
tables and acceptance summaries (one process per core).

npslam reproduce sim   --out runs/reproduce-sim   [--seeds 0-9] [--presets paper,hard,aliasing,tiles]
npslam reproduce paper --out runs/reproduce-paper [--seeds 0-9] [--reports 0-2]
(both take --methods ol,r-slam,... and the config options; `paper` runs the authors' simulation, preset
mu2016, and --reports writes a full pipeline run with report.html for those seeds)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from npslam_cli.config import NpslamConfig, SimulateConfig
from npslam_cli.core.optimize import optimize
from npslam_cli.errors import ConfigError
from npslam_cli.progress import Progress
from npslam_cli.reporting.metrics import evaluate
from npslam_cli.sources.simulate import simulate

PRESETS = ("paper", "hard", "aliasing", "tiles")
# tiles: K = 10 copies of the scene (150 objects). nn and r-slam stay in: on tiles seed 0 (8418 detections)
# nn took 18 s and r-slam 1 s, against np-graph 22 s, oracle 17 s and mu2016 90 s (five batch solves).
PRESET_OPTIONS: dict[str, dict[str, Any]] = {"tiles": {"tiles": 10}}

Row = dict[str, Any]
Check = Callable[[dict[str, Row], str], bool]


def sim_config(preset: str, seed: int) -> SimulateConfig:
    """The simulation of a preset and seed (validated at run time: presets are added beside this)."""
    return SimulateConfig.model_validate({"preset": preset, "seed": seed, **PRESET_OPTIONS.get(preset, {})})


def _one(job: tuple[str, int, NpslamConfig]) -> list[Row]:
    preset, seed, cfg = job
    log = simulate(sim_config(preset, seed))
    rows = []
    for m in cfg.run.methods:
        if m == "oracle" and "gt_object" not in log.measurements.columns:
            continue
        t0 = time.perf_counter()
        res = optimize(log, log.odometry, cfg.optimize.model_copy(update={"method": m}))
        seconds = time.perf_counter() - t0
        met = evaluate(res, log, cfg.report.match_gate, cfg.report.rpe_delta, cfg.report.align, cfg.report.rpe_unit)
        rows.append({"preset": preset, "seed": seed, "method": m, "n_detections": len(log.measurements), "seconds": seconds,
                     **{k: v for k, v in met.items() if k != "skipped"}})
    return rows


def _report(job: tuple[int, Path, NpslamConfig]) -> str:
    """A full pipeline run (log, fbf, every method, report.html) of the authors' simulation for one seed."""
    from npslam_cli import pipeline

    seed, out, base = job
    cfg = base.model_copy(update={"simulate": sim_config("mu2016", seed)})
    log_dir = out / "logs" / f"seed{seed}"
    pipeline.simulate(cfg, log_dir, force=True)
    pipeline.run(cfg, out / f"seed{seed}", log_dir=log_dir, force=True)
    return str(out / f"seed{seed}" / "report" / "report.html")


def reproduce(seeds: list[int], presets: tuple[str, ...], cfg: NpslamConfig | None = None, workers: int | None = None,
              reports: tuple[tuple[int, Path], ...] = (), progress: Progress | None = None) -> dict[str, Any]:
    """Metrics of `cfg.run.methods` (default: every method) on every preset and seed, one process per core,
    rows in job order (the tiles jobs, the longest, start first); `reports` (seed, folder) also writes full
    runs (`_report`). `cfg`'s optimize and report sections apply; the simulations are the presets'."""
    cfg = cfg or NpslamConfig()
    jobs = [(p, s, cfg) for p in presets for s in seeds]
    order = sorted(range(len(jobs)), key=lambda n: jobs[n][0] != "tiles")
    per_job: dict[int, list[Row]] = {}
    written: list[str] = []
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
        futs: dict[Future[Any], int] = {pool.submit(_one, jobs[n]): n for n in order}
        futs.update({pool.submit(_report, (seed, out, cfg)): -1 for seed, out in reports})
        for done, f in enumerate(as_completed(futs), 1):
            if futs[f] < 0:
                written.append(f.result())
            else:
                per_job[futs[f]] = f.result()
            if progress:
                progress("reproduce", done, len(futs))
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
        summ = result.get(f"summary_{preset}") or summary(result["rows"], preset)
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


def parse_seeds(text: str, option: str = "--seeds") -> list[int]:
    """'0-9', '3' or '0,2,5' (a ConfigError naming `option` for anything else)."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        if not lo.isdigit() or not (hi or lo).isdigit() or int(hi or lo) < int(lo):
            raise ConfigError(f"{option} {text}: expected seeds as 0-9, 3 or 0,2,5")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def run_reproduction(cfg: NpslamConfig, what: str, out: Path, seeds: str = "0-9", presets: str = ",".join(PRESETS),
                     reports: str = "", workers: int | None = None,
                     progress: Progress | None = None) -> tuple[dict[str, Any], tuple[str, ...], Path]:
    """`npslam reproduce sim|paper`: the jobs, the result (`reproduce`) written to out/reproduce-<what>.json;
    returns it, the presets and the file. `paper` is the preset mu2016; `reports` (paper only) are the seeds
    that also get a full run with report.html."""
    seed_list = parse_seeds(seeds)
    names = ("mu2016",) if what == "paper" else tuple(p.strip() for p in presets.split(",") if p.strip())
    if not names:
        raise ConfigError("--presets: name at least one preset")
    for p in names:
        try:
            sim_config(p, seed_list[0])
        except ValidationError as exc:
            raise ConfigError(f"--presets: preset {p!r} is not available: {exc.errors()[0]['msg']}") from exc
    full = tuple((s, Path(out)) for s in parse_seeds(reports, "--reports")) if what == "paper" and reports else ()
    result = reproduce(seed_list, names, cfg, workers, full, progress)
    Path(out).mkdir(parents=True, exist_ok=True)
    path = Path(out) / f"reproduce-{what}.json"
    summarised = {**result, **{f"summary_{p}": summary(result["rows"], p) for p in names}}
    path.write_text(json.dumps(summarised, indent=2, default=float) + "\n")
    return summarised, names, path


if __name__ == "__main__":  # python -m npslam_cli.reproduce ... is npslam reproduce ...
    import sys

    from npslam_cli.cli import app

    app(["reproduce", *sys.argv[1:]], prog_name="npslam")

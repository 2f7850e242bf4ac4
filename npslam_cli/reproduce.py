"""`make reproduce-sim`: the paper's simulation over 10 seeds, every method, one table.

python -m npslam_cli.reproduce sim --out runs/reproduce-sim [--seeds 0-9]
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import track
from rich.table import Table

from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.metrics import evaluate
from npslam_cli.optimize import METHOD_ORDER, optimize
from npslam_cli.simulate import simulate

METHODS = METHOD_ORDER


def _one(job: tuple[str, int]) -> list[dict[str, Any]]:
    preset, seed = job
    log = simulate(SimulateConfig(seed=seed, preset=preset))
    rows = []
    for m in METHODS:
        res = optimize(log, log.odometry, OptimizeConfig(method=m))
        met = evaluate(res, log)
        rows.append({"preset": preset, "seed": seed, "method": m, "n_detections": len(log.measurements),
                     **{k: v for k, v in met.items() if k != "skipped"}})
    return rows


def reproduce_sim(seeds: list[int], presets: tuple[str, ...] = ("paper", "hard"), workers: int | None = None) -> dict[str, Any]:
    """Metrics of every method on every seed and preset (one process per core, results in job order)."""
    jobs = [(p, s) for p in presets for s in seeds]
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
        per_job = list(track(pool.map(_one, jobs), total=len(jobs), description="reproduce-sim", transient=True))
    return {"rows": [r for rows in per_job for r in rows]}


def _summary(rows: list[dict[str, Any]], preset: str) -> dict[str, Any]:
    by = {(r["seed"], r["method"]): r for r in rows if r["preset"] == preset}
    seeds = sorted({s for s, _ in by})
    np_ = [by[(s, "np-graph")] for s in seeds]
    out = {
        "seeds": len(seeds),
        "np_graph_exactly_15": sum(r["n_objects"] == 15 for r in np_),
        "np_graph_within_1": sum(abs(r["n_objects"] - 15) <= 1 for r in np_),
        "np_graph_all_matched_le6_iters": sum(r["n_objects"] == 15 and r["matched"] == 15 and r["iterations"] <= 6 for r in np_),
        "ate_np_lt_rslam_lt_ol": sum(by[(s, "np-graph")]["ate_rmse"] < by[(s, "r-slam")]["ate_rmse"] < by[(s, "ol")]["ate_rmse"]
                                     for s in seeds),
        "np_within_10pct_of_oracle_ate": sum(by[(s, "np-graph")]["ate_rmse"] <= 1.1 * by[(s, "oracle")]["ate_rmse"] for s in seeds),
        "np_within_10pct_of_oracle_object_error": sum(
            by[(s, "np-graph")]["mean_matched_distance"] <= 1.1 * by[(s, "oracle")]["mean_matched_distance"] for s in seeds),
        "r_slam_at_most_5_objects": sum(by[(s, "r-slam")]["n_objects"] <= 5 for s in seeds),
        "ol_objects_equal_detections": sum(by[(s, "ol")]["n_objects"] == by[(s, "ol")]["n_detections"] for s in seeds),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("what", choices=["sim"])
    ap.add_argument("--out", type=Path, default=Path("runs/reproduce-sim"))
    ap.add_argument("--seeds", default="0-9")
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    seeds = list(range(int(lo), int(hi or lo) + 1))
    result = reproduce_sim(seeds)
    console = Console(width=200)
    for preset in ("paper", "hard"):
        t = Table(title=f"preset {preset}: ATE RMSE (m) / objects per method and seed")
        t.add_column("seed", justify="right")
        t.add_column("dets", justify="right")
        for m in METHODS:
            t.add_column(m, justify="right")
        for s in seeds:
            rs = {r["method"]: r for r in result["rows"] if r["preset"] == preset and r["seed"] == s}
            t.add_row(str(s), str(rs["ol"]["n_detections"]),
                      *[f"{rs[m]['ate_rmse']:.3f} / {rs[m]['n_objects']}" for m in METHODS])
        console.print(t)
        result[f"summary_{preset}"] = _summary(result["rows"], preset)
        console.print(f"summary {preset}: {result[f'summary_{preset}']}")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "reproduce-sim.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    console.print(f"written {a.out / 'reproduce-sim.json'}")


if __name__ == "__main__":
    main()

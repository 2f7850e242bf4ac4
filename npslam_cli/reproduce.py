"""The reproductions' acceptance criteria per simulation preset, their per-seed summaries and tables:
`npslam sweep` applies them to the cells of preset inputs (`make reproduce-sim` and `make reproduce-paper` run
the specs examples/reproduce-sim.yaml and examples/reproduce-paper.yaml)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rich.console import Console
from rich.table import Table

from npslam_cli.errors import ConfigError

Row = dict[str, Any]
Check = Callable[[dict[str, Row], str], bool | None]  # None: its reference method did not run


def _ate_within(other: str, factor: float) -> Check:
    return lambda rs, m: rs[m]["ate_rmse"] <= factor * rs[other]["ate_rmse"] if other in rs else None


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
            judged = {name: [ok(by[s], m) for s in seeds] for name, ok in CRITERIA.get(preset, [])}
            out[m] = {name: "n/a" if None in v else sum(bool(x) for x in v) for name, v in judged.items()}
    if "np-graph" in out:
        out["accepted"] = all(v == len(seeds) for v in out["np-graph"].values() if v != "n/a")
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

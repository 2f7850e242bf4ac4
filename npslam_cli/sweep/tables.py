"""The sweep's results as tables: cells.parquet's rows (`cell_table`) and what `npslam sweep` prints (per
method, the acceptance summaries and the counts of cells computed and reused)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from npslam_cli.sweep.cells import COUNTS
from npslam_cli.sweep.planning import Cell


@dataclass
class SweepResult:
    table: pd.DataFrame
    computed: int
    reused: int
    failed: int
    folder: Path
    dashboard: str | None
    params: list[str]


def cell_table(cells: list[Cell], params: list[str]) -> pd.DataFrame:
    """cells.parquet: one row per cell in plan order: what the spec says of it, then what cell.json holds, and
    its folder relative to the sweep folder."""
    rows = []
    for c in cells:
        st = c.stored
        rows.append({**c.head(), "status": st.get("status"), "error": st.get("error"), **st.get("metrics", {}),
                     "optimize_seconds": st.get("optimize_seconds"), "seconds": st.get("seconds"),
                     "folder": os.path.relpath(c.folder, Path(c.folder).parent.parent)})
    table = pd.DataFrame(rows)
    for col in table.columns:  # counts stay integers where a failed or skipped cell leaves a gap (nullable Int64)
        v = table[col]
        counts = col in COUNTS or col.startswith("n_")
        if counts and v.dtype == float and v.notna().any() and bool((v.dropna() % 1 == 0).all()):
            table[col] = v.astype("Int64")
    return table


def _cell_text(v: Any) -> str:
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() and abs(v) < 1e9 else f"{v:.3f}"
    return str(v)


def print_sweep(console: Any, result: SweepResult) -> None:
    """A table per method over the grid (the presets' acceptance tables for a sweep without a grid), then
    the counts and where everything is."""
    from rich.table import Table

    from npslam_cli.reporting.sweep import acceptance, method_tables

    for method, t in method_tables(result.table, result.params).items():
        rt = Table(title=f"{method}: mean over inputs per grid point")
        for col in t.columns:
            rt.add_column(str(col), justify="right")
        for row in t.itertuples(index=False):
            rt.add_row(*[_cell_text(v) for v in row])
        console.print(rt)
    if not result.params:
        from npslam_cli.reproduce import print_tables

        ok = result.table[result.table["status"] == "ok"]
        methods = tuple(dict.fromkeys(result.table["method"]))
        for _, rows in ok[ok["preset"].notna()].groupby("entry", sort=True):
            print_tables(console, {"rows": rows.to_dict("records")}, (str(rows["preset"].iloc[0]),), methods)
    else:
        for label, _, summ in acceptance(result.table, result.params):
            judged = {m: summ[m] for m in ("np-graph", "mu2016") if m in summ}
            verdict = "" if "accepted" not in summ else (" (np-graph accepted)" if summ["accepted"] else " (np-graph NOT accepted)")
            console.print(f"acceptance {label}, seeds passing of {summ['seeds']}{verdict}: " + "; ".join(
                f"{m} " + ", ".join(f"{k} {v}" for k, v in crit.items()) for m, crit in judged.items()))
    skipped = int((result.table["status"] == "skipped").sum())
    distinct = result.table["cell"].nunique()
    console.print(f"{len(result.table)} cells ({distinct} distinct): {result.computed} computed, {result.reused} reused, "
                  f"{result.failed} failed"
                  + (f", {skipped} skipped (the oracle needs ground-truth associations)" if skipped else ""))
    console.print(f"table: {result.folder / 'cells.parquet'}   report: {result.folder / 'report' / 'index.html'}")

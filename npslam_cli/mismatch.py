"""The acceptance of np-graph on logs that lie about their noise (examples/mismatch.yaml, `make reproduce-mismatch`):
per preset and setting (true / stated noise of the measurements and the odometry, detection offset), how many
cells pass each criterion, from a sweep's cells.parquet.

    python -m npslam_cli.mismatch runs/reproduce-mismatch/cells.parquet [--markdown]
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import pandas as pd

from npslam_cli.errors import InputError

TOLERANCE = {"paper": lambda n: 1, "hard": lambda n: 1, "mu2016": lambda n: 1, "aliasing": lambda n: 2,
             "tiles": lambda n: 0.02 * n}
NAME = re.compile(r"(?P<preset>\S+) m=(?P<m>[\d.]+) o=(?P<o>[\d.]+) off=(?P<off>-?\d+)")
NOISE = ("meas_sigma", "odom_sigma_xy", "odom_sigma_theta")
CRITERIA = ("objects", "ATE <= 1.2 x oracle", "ATE <= ol", "noise within 25%")


def cell_checks(cells: pd.DataFrame) -> pd.DataFrame:
    """One row per input and seed with np-graph's pass/fail per criterion (the inputs named PRESET m= o= off=)."""
    rows: list[dict[str, Any]] = []
    ok = cells[cells["status"] == "ok"] if "status" in cells.columns else cells
    for (name, seed), g in ok.groupby(["input", "seed"], sort=False):
        match = NAME.fullmatch(str(name))
        by = {r["method"]: r for _, r in g.iterrows()}
        if match is None or "np-graph" not in by:
            continue
        np_, n_true = by["np-graph"], int(by["np-graph"]["n_true"])
        row: dict[str, Any] = {"preset": match["preset"], "setting": f"m={match['m']} o={match['o']} off={match['off']}",
                               "seed": int(seed)}
        row["objects"] = bool(abs(int(np_["n_objects"]) - n_true) <= TOLERANCE[match["preset"]](n_true)
                              and np_["matched"] >= 0.95 * n_true)
        row["ATE <= 1.2 x oracle"] = bool(np_["ate_rmse"] <= 1.2 * by["oracle"]["ate_rmse"]) if "oracle" in by else None
        row["ATE <= ol"] = bool(np_["ate_rmse"] <= by["ol"]["ate_rmse"]) if "ol" in by else None
        ratios = [np_.get(f"noise_ratio_{k}") for k in NOISE]
        row["noise within 25%"] = (bool(all(abs(float(r) - 1.0) <= 0.25 for r in ratios))
                                   if all(r is not None and pd.notna(r) for r in ratios) else None)
        for k, r in zip(NOISE, ratios, strict=True):
            row[f"ratio {k}"] = float(r) if r is not None and pd.notna(r) else float("nan")
        row["ate"], row["ate_oracle"] = float(np_["ate_rmse"]), float(by["oracle"]["ate_rmse"]) if "oracle" in by else float("nan")
        row["ate_ol"] = float(by["ol"]["ate_rmse"]) if "ol" in by else float("nan")
        row["objects_found"], row["truth"], row["matched"] = int(np_["n_objects"]), n_true, int(np_["matched"])
        rows.append(row)
    return pd.DataFrame(rows)


def acceptance(checks: pd.DataFrame) -> pd.DataFrame:
    """Per preset and setting, then per preset over every setting: cells passing each criterion (of n)."""
    out = []
    groups = list(checks.groupby(["preset", "setting"], sort=False))
    groups += [((p, "all"), g) for p, g in checks.groupby("preset", sort=False)]
    for keys, g in groups:
        row = {"preset": keys[0], "setting": keys[1], "cells": len(g)}
        for c in CRITERIA:
            v = g[c].dropna()
            row[c] = f"{int(v.sum())}/{len(v)}" if len(v) else "n/a"
        row["ATE / oracle (median)"] = f"{(g['ate'] / g['ate_oracle']).median():.3f}"
        out.append(row)
    return pd.DataFrame(out)


def markdown(table: pd.DataFrame) -> str:
    """A GitHub table (docs/reproductions.md's)."""
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" if c in ("preset", "setting") else "---:" for c in cols) + "|"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    path = Path(argv[0])
    if not path.is_file():
        print(f"npslam: error: {InputError(path, 'not found (a sweep folder cells.parquet)')}", file=sys.stderr)
        return 1
    table = acceptance(cell_checks(pd.read_parquet(path)))
    with pd.option_context("display.max_rows", None, "display.width", 200):
        print(markdown(table) if "--markdown" in argv else table.to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

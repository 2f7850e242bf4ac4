"""The page of a sweep (`npslam sweep`): a table per method over the grid, heat maps of the object-count error
and the ATE over two chosen parameters, the presets' acceptance criteria, and the cells that failed."""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from npslam_cli.reporting.pages import CSS  # noqa: E402

DPI = 110
# the per-cell values the tables and heat maps average: (column, title); count_abs is |n_objects - n_true|
VALUES = [("count_abs", "|objects - truth|"), ("ate_rmse", "ATE RMSE (m)"), ("matched", "matched"), ("ari", "ARI"),
          ("n_objects", "objects"), ("optimize_seconds", "optimize s")]


def with_count_error(table: pd.DataFrame) -> pd.DataFrame:
    """The cells that ran, with `count_abs` = |n_objects - n_true| where the truth is known."""
    ok = table[table["status"] == "ok"].copy()
    if {"n_objects", "n_true"} <= set(ok.columns):
        ok["count_abs"] = (ok["n_objects"] - ok["n_true"]).abs()
    return ok


def axes_of(params: list[str], x: str | None = None, y: str | None = None) -> tuple[str, str]:
    """The heat maps' axes: the ones chosen, else the first two grid keys, filled up with input and method."""
    pool = [*params, "input", "method"]
    x = x or next(p for p in pool if p != y)
    y = y or next(p for p in pool if p != x)
    return x, y


def method_tables(table: pd.DataFrame, params: list[str]) -> dict[str, pd.DataFrame]:
    """Per method, one row per grid point: the number of cells and the mean of each value over the inputs."""
    ok = with_count_error(table)
    out: dict[str, pd.DataFrame] = {}
    cols = [c for c, _ in VALUES if c in ok.columns]
    for method, rows in ok.groupby("method", sort=False):
        if params:
            g = rows.groupby(params, sort=True, dropna=False)
            t = g[cols].mean(numeric_only=True)
            t.insert(0, "cells", g.size())
            t = t.reset_index()
        else:
            t = pd.DataFrame([{"cells": len(rows), **rows[cols].mean(numeric_only=True).to_dict()}])
        out[str(method)] = t.rename(columns=dict(VALUES))
    return out


def _heat(ax: Any, grid: pd.DataFrame, title: str, vmin: float | None = None) -> None:
    vals = grid.to_numpy(dtype=float)
    im = ax.imshow(vals, cmap="viridis_r", aspect="auto", origin="lower", vmin=vmin)
    ax.set_xticks(range(grid.shape[1]), [str(c) for c in grid.columns], rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(grid.shape[0]), [str(i) for i in grid.index], fontsize=8)
    ax.set_xlabel(str(grid.columns.name))
    ax.set_ylabel(str(grid.index.name))
    ax.set_title(title, fontsize=10)
    for (i, j), v in np.ndenumerate(vals):
        if np.isfinite(v):  # white on the dark end of the colour map
            ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=7, color="white" if im.norm(v) > 0.6 else "black")
    plt.colorbar(im, ax=ax, fraction=0.046, pad=0.04)


def heatmaps(table: pd.DataFrame, params: list[str], folder: Path, x: str | None = None, y: str | None = None) -> list[str]:
    """One PNG per method (one in all when `method` is an axis): the mean object-count error and ATE over
    (x, y), averaged over every other dimension of the sweep. Returns the file names."""
    ok = with_count_error(table)
    x, y = axes_of(params, x, y)
    shown = [(c, t) for c, t in VALUES[:2] if c in ok.columns and ok[c].notna().any()]
    if ok.empty or not shown or x not in ok.columns or y not in ok.columns:
        return []
    groups = [("all methods", ok)] if "method" in (x, y) else list(ok.groupby("method", sort=False))
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for method, rows in groups:
        fig, axs = plt.subplots(1, len(shown), figsize=(5.2 * len(shown), 4.0), squeeze=False)
        for ax, (col, title) in zip(axs[0], shown, strict=True):
            grid = rows.pivot_table(index=y, columns=x, values=col, aggfunc="mean", sort=True)
            _heat(ax, grid, f"{method}: mean {title}", 0.0 if col == "count_abs" else None)  # a count error of 0 is best
        fig.tight_layout()
        name = f"heatmap_{str(method).replace(' ', '_')}.png"
        fig.savefig(folder / name, dpi=DPI, metadata={"Software": None})
        plt.close(fig)
        names.append(name)
    return names


def acceptance(table: pd.DataFrame, params: list[str]) -> list[tuple[str, str, dict[str, Any]]]:
    """The presets' acceptance criteria (`reproduce.CRITERIA`) per simulate input and grid point, where np-graph
    or mu2016 ran on every seed of it."""
    from npslam_cli.reproduce import CRITERIA, summary

    ok = table[(table["status"] == "ok") & table["preset"].notna()] if "preset" in table.columns else table.iloc[:0]
    out = []
    keys = params or []
    for _, rows in ok.groupby("entry", sort=True):  # per input of the spec: two of one preset may differ
        preset = str(rows["preset"].iloc[0])
        if preset not in CRITERIA:
            continue
        points = [((), rows)] if not keys else list(rows.groupby(keys, sort=True, dropna=False))
        for point, sub in points:
            values = point if isinstance(point, tuple) else (point,)
            label = str(sub["input"].iloc[0]).rsplit("-s", 1)[0] + "".join(f", {k}={v}" for k, v in zip(keys, values, strict=False))
            summ = summary(sub.to_dict("records"), preset)
            if any(m in summ for m in ("np-graph", "mu2016")):
                out.append((label, preset, summ))
    return out


def page(table: pd.DataFrame, params: list[str], figures: list[str], figure_dir: Path) -> str:
    """index.html: one self-contained page (figures embedded)."""
    from npslam_cli.reproduce import CRITERIA

    e = html.escape
    n_fail = int((table["status"] == "failed").sum())
    parts = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'><title>npslam sweep</title>",
             f"<style>{CSS}</style></head><body>", "<h1>npslam sweep</h1>",
             f"<p>{len(table)} cells: {table['input'].nunique()} inputs × {table['method'].nunique()} methods"
             + (f" × grid over {e(', '.join(params))}" if params else "") + f"; {n_fail} failed. One row per cell in "
             "cells.parquet.</p>"]
    for method, t in method_tables(table, params).items():
        parts.append(f"<h2>{e(method)}</h2>" + t.to_html(index=False, float_format=lambda v: f"{v:.3f}", na_rep="-"))
    if figures:
        parts.append("<h2>Heat maps</h2><p>Mean over every other dimension of the sweep (inputs, seeds).</p>")
        for f in figures:
            data = base64.b64encode((figure_dir / f).read_bytes()).decode()
            parts.append(f"<figure><img alt='{e(f)}' src='data:image/png;base64,{data}'><figcaption>figures/{e(f)}"
                         "</figcaption></figure>")
    acc = acceptance(table, params)
    if acc:
        parts.append("<h2>Acceptance (seeds passing each criterion)</h2>")
        for label, preset, summ in acc:
            judged = [m for m in ("np-graph", "mu2016") if m in summ]
            rows = "".join(f"<tr><td>{e(name)}</td>" + "".join(f"<td>{summ[m][name]}</td>" for m in judged) + "</tr>"
                           for name, _ in CRITERIA[preset])
            verdict = f", np-graph {'accepted' if summ.get('accepted') else 'NOT accepted'}" if "accepted" in summ else ""
            parts.append(f"<h3>{e(label)} (of {summ['seeds']} seeds{verdict})</h3><table><tr><th>criterion</th>"
                         + "".join(f"<th>{e(m)}</th>" for m in judged) + f"</tr>{rows}</table>")
    failed = table[table["status"] == "failed"]
    if len(failed):
        parts.append("<h2>Failed cells</h2><ul>")
        parts += [f"<li>{e(str(r['input']))} {e(str(r['method']))}: {e(str(r['error']))}</li>" for _, r in failed.iterrows()]
        parts.append("</ul>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def build_sweep_report(table: pd.DataFrame, params: list[str], folder: Path, x: str | None = None,
                       y: str | None = None) -> list[str]:
    """folder/index.html and folder/figures/heatmap_*.png; returns the figure names."""
    figures = heatmaps(table, params, folder / "figures", x, y)
    (folder / "index.html").write_text(page(table, params, figures, folder / "figures"))
    return figures

"""The benchmarks' summary: each test records its timing with `bench_record`; at the end of the
session the timings and the speed ratios go to runs/bench/summary.md (and the terminal)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

# tests/helpers.py (the shared-data path, the npslam command, the recording fabricators) for the benchmarks too
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

SUMMARY = Path(__file__).resolve().parent.parent / "runs" / "bench" / "summary.md"
SCALE = SUMMARY.with_name("scale.md")  # written by test_bench_scale.py (the table of cost against size)
STARTED = time.time()
RESULTS: dict[str, dict[str, float]] = {}
VALUES: dict[str, tuple[float, str]] = {}  # measurements that are not timings (bench_value)

# (label, numerator, denominator, target: the ratio should stay at or below it, or None)
RATIOS: list[tuple[str, str, str, float | None]] = [
    ("np-graph / mu2016, `npslam optimize` process, paper seed 0", "process np-graph", "process mu2016", 1.0),
    ("np-graph `npslam optimize` / the plain gtsam script of the published rules, paper seed 0", "process np-graph",
     "process plain mu2016 script", 1.2),
    ("np-graph `npslam optimize --no-viewer` / the plain script, paper seed 0", "process np-graph --no-viewer",
     "process plain mu2016 script", 1.2),
    ("np-graph / oracle, in-process optimize, tiles K=10 seed 0", "tiles np-graph", "tiles oracle", 5.0),
]
# (label, numerator, denominator, target: the ratio should reach at least it); a rate as a ratio of
# times: decode-only time / ingest time = ingest frames/s / decode-only frames/s
RATIOS_AT_LEAST: list[tuple[str, str, str, float]] = [
    ("ingest fps / decode-only fps, TUM cabinet (58 frames)", "decode-only, TUM cabinet",
     "detect-ingest stage, TUM cabinet", 0.7),
    ("ingest fps / decode-only fps, cabinet x5 (290 frames)", "decode-only, TUM long",
     "detect-ingest stage, TUM long", 0.7),
    ("ingest fps / decode-only fps, cabinet MCAP x4 (232 frames)", "decode-only, MCAP long",
     "detect-ingest stage, MCAP long", 0.7),
]
# (label, key, target: the mean should stay at or below it, seconds)
LIMITS: list[tuple[str, str, float]] = [
    ("`npslam --help`", "startup: npslam --help", 0.3),
    ("`npslam optimize --help`", "startup: npslam optimize --help", 0.5),
]


@pytest.fixture
def bench_record(benchmark: Any) -> Callable[[str], None]:
    """Call with a key after the benchmark ran: its mean, min and rounds go into the summary."""

    def record(key: str) -> None:
        meta = getattr(benchmark, "stats", None)
        stats = getattr(meta, "stats", None)
        if stats is not None and getattr(stats, "rounds", 0):
            RESULTS[key] = {"mean": float(stats.mean), "min": float(stats.min), "rounds": float(stats.rounds)}

    return record


@pytest.fixture
def bench_value() -> Callable[[str, float, str], None]:
    """Call with a key, a value and its unit: a measurement that is not a timing (peak RSS, ...)."""

    def record(key: str, value: float, unit: str) -> None:
        VALUES[key] = (float(value), unit)

    return record


def summary_lines() -> list[str]:
    """The markdown table of timings and ratios."""
    lines = ["# make bench", "", "| benchmark | mean (s) | min (s) | rounds |", "|---|---:|---:|---:|"]
    lines += [f"| {k} | {v['mean']:.3f} | {v['min']:.3f} | {int(v['rounds'])} |" for k, v in RESULTS.items()]
    lines += ["", "| ratio of means | value | target |", "|---|---:|---|"]
    for label, num, den, target in RATIOS:
        if num in RESULTS and den in RESULTS:
            r = RESULTS[num]["mean"] / RESULTS[den]["mean"]
            verdict = "-" if target is None else (f"<= {target:g}: " + ("met" if r <= target else "NOT met"))
            lines.append(f"| {label} | {r:.2f} | {verdict} |")
        else:
            lines.append(f"| {label} | not measured | {'-' if target is None else f'<= {target:g}'} |")
    for label, num, den, least in RATIOS_AT_LEAST:
        if num in RESULTS and den in RESULTS:
            r = RESULTS[num]["mean"] / RESULTS[den]["mean"]
            lines.append(f"| {label} | {r:.2f} | >= {least:g}: {'met' if r >= least else 'NOT met'} |")
        else:
            lines.append(f"| {label} | not measured | >= {least:g} |")
    lines += ["", "| mean time | value (s) | target |", "|---|---:|---|"]
    for label, key, limit in LIMITS:
        got = f"{RESULTS[key]['mean']:.3f}" if key in RESULTS else "not measured"
        met = "" if key not in RESULTS else (": met" if RESULTS[key]["mean"] <= limit else ": NOT met")
        lines.append(f"| {label} | {got} | <= {limit:g} s{met} |")
    if VALUES:
        lines += ["", "| measurement | value | unit |", "|---|---:|---|"]
        lines += [f"| {k} | {v:.3f} | {u} |" for k, (v, u) in VALUES.items()]
    return lines


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if RESULTS or VALUES:
        SUMMARY.parent.mkdir(parents=True, exist_ok=True)
        SUMMARY.write_text("\n".join(summary_lines()) + "\n")


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    if RESULTS or VALUES:
        terminalreporter.section("bench summary")
        for line in summary_lines():
            terminalreporter.write_line(line)
        terminalreporter.write_line(f"written {SUMMARY}")
    if SCALE.exists() and SCALE.stat().st_mtime >= STARTED:
        terminalreporter.section("optimize cost against the log's size")
        for line in SCALE.read_text().splitlines():
            terminalreporter.write_line(line)
        terminalreporter.write_line(f"written {SCALE} and {SCALE.with_suffix('.png')}")

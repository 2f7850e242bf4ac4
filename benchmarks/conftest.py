"""The benchmarks' summary: each test records its timing with `bench_record`; at the end of the
session the timings and the speed ratios go to runs/bench/summary.md (and the terminal)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

SUMMARY = Path(__file__).resolve().parent.parent / "runs" / "bench" / "summary.md"
RESULTS: dict[str, dict[str, float]] = {}

# (label, numerator, denominator, target: the ratio should stay at or below it, or None)
RATIOS: list[tuple[str, str, str, float | None]] = [
    ("np-graph / mu2016, `npslam optimize` process, paper seed 0", "process np-graph", "process mu2016", 1.0),
    ("np-graph / oracle, in-process optimize, tiles K=10 seed 0", "tiles np-graph", "tiles oracle", 5.0),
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
    return lines


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if RESULTS:
        SUMMARY.parent.mkdir(parents=True, exist_ok=True)
        SUMMARY.write_text("\n".join(summary_lines()) + "\n")


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    if RESULTS:
        terminalreporter.section("bench summary")
        for line in summary_lines():
            terminalreporter.write_line(line)
        terminalreporter.write_line(f"written {SUMMARY}")

"""`make bench`: how the cost of optimize grows with the log, on the `tiles` preset at three sizes.

S = 1 tile (the paper's size), M = 10 tiles, L = 100 tiles (about 64k poses, 105k detections,
1,500 objects). For each size and each of np-graph, mu2016 and the oracle, one `npslam optimize`
process: wall time per part (from its timing.json: association, class posterior, solve,
marginals, moves, read, write), iterations, peak RSS, and the errors (object-count error,
matched objects, ATE), so that speed never hides a loss of accuracy. The oracle (true
association, ISAM2 then batch LM) is the limit np-graph is compared with.

`NPSLAM_BENCH_SIZES=S,M` leaves L out (it takes tens of minutes). The table goes to
runs/bench/scale.md and the plot (time against detections, log-log) to runs/bench/scale.png.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from npslam_cli import pipeline
from npslam_cli.config import NpslamConfig, SimulateConfig
from npslam_cli.io.artifacts import read_map
from npslam_cli.reporting.metrics import evaluate

OUT = Path(__file__).resolve().parent.parent / "runs" / "bench"
SIZES = {"S": 1, "M": 10, "L": 100}
METHODS = ("oracle", "np-graph", "mu2016")
PARTS = ("read", "prepare", "association", "class_posterior", "solve", "marginals", "moves", "tables", "write")
ROWS: list[dict[str, Any]] = []

# a whole `npslam optimize` in a child process that reports its own peak RSS: VmHWM of its address space
# (KiB; ru_maxrss would keep the forking parent's peak across exec), ru_maxrss where /proc is missing
_CHILD = """
import os, resource, sys
from npslam_cli.cli import app
try:
    app()
finally:
    try:
        kib = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
    except (OSError, StopIteration):
        kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with open(os.environ["NPSLAM_BENCH_RSS"], "w") as f:
        f.write(str(kib))
"""


def _sizes() -> list[str]:
    return [s.strip() for s in os.environ.get("NPSLAM_BENCH_SIZES", "S,M,L").split(",") if s.strip()]


@pytest.fixture(scope="module", params=[s for s in SIZES if s in _sizes()])
def tiles_run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    """The size's log (simulate tiles, seed 0) and its fbf-init, written once per size."""
    size = request.param
    root = tmp_path_factory.mktemp(f"scale-{size}")
    cfg = NpslamConfig(simulate=SimulateConfig.model_validate({"preset": "tiles", "tiles": SIZES[size], "seed": 0}))
    pipeline.simulate(cfg, root / "log")
    pipeline.fbf_init(cfg, root / "log", root / "fbf")
    return size, root


@pytest.fixture(scope="module", autouse=True)
def scale_table():
    yield
    if ROWS:
        write_table(ROWS)


@pytest.mark.parametrize("method", METHODS)
def test_bench_scale(benchmark, bench_record, tiles_run, method):
    """One `npslam optimize` process per size and method; its parts, peak RSS and errors go to the table."""
    size, root = tiles_run
    out = root / f"optimize-{method}"
    rss = root / f"rss-{method}"
    cmd = [sys.executable, "-c", _CHILD, "optimize", str(root / "fbf"), str(out), "--method", method, "--force"]
    env = {**os.environ, "NPSLAM_BENCH_RSS": str(rss)}
    t0 = time.perf_counter()
    proc = benchmark.pedantic(subprocess.run, args=(cmd,), kwargs={"capture_output": True, "text": True, "env": env},
                              rounds=1, iterations=1)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-2000:]
    bench_record(f"tiles {size} {method}")
    log = pipeline.load_log(root / "log")
    res = read_map(out)
    m = evaluate(res, log)
    timing = json.loads((out / "timing.json").read_text())
    ROWS.append({"size": size, "tiles": SIZES[size], "method": method, "poses": len(log.odometry),
                 "detections": len(log.measurements), "objects_true": len(log.gt_objects) if log.gt_objects is not None else 0,
                 "wall_s": wall, "optimize_s": timing.get("seconds", float("nan")), "parts": timing.get("parts", {}),
                 "iterations": len(res.iterations) if res.iterations is not None else 0,
                 "peak_rss_mb": int(rss.read_text()) / 1024.0, "n_objects": m["n_objects"], "count_error": m["count_error"],
                 "matched": m["matched"], "ate_m": m["ate_rmse"]})
    assert m["n_objects"] > 0


def write_table(rows: list[dict[str, Any]]) -> None:
    """runs/bench/scale.md (the table, np-graph / oracle per size, association cost per detection) and scale.png."""
    OUT.mkdir(parents=True, exist_ok=True)
    head = ["size", "method", "poses", "detections", "wall (s)", "optimize (s)", *PARTS, "iters", "peak RSS (MB)", "objects (true)",
            "count error", "matched", "ATE (m)"]
    lines = ["# make bench: optimize on the tiles preset (seed 0)", "", "| " + " | ".join(head) + " |",
             "|" + "---|" * len(head)]
    for r in rows:
        parts = [f"{r['parts'].get(p, 0.0):.1f}" for p in PARTS]
        lines.append(f"| {r['size']} | {r['method']} | {r['poses']} | {r['detections']} | {r['wall_s']:.1f} | "
                     f"{r['optimize_s']:.1f} | "
                     + " | ".join(parts) + f" | {r['iterations']} | {r['peak_rss_mb']:.0f} | "
                     f"{r['n_objects']} ({r['objects_true']}) | {r['count_error']} | {r['matched']} | {r['ate_m']:.3f} |")
    lines += ["", "| size | np-graph / oracle (wall) | np-graph / oracle (optimize) | mu2016 / oracle (wall) | "
              "np-graph association per detection (ms) |", "|---|---:|---:|---:|---:|"]
    by = {(r["size"], r["method"]): r for r in rows}
    for size in SIZES:
        o = by.get((size, "oracle"))
        n = by.get((size, "np-graph"))
        mu = by.get((size, "mu2016"))
        if o is None and n is None:
            continue
        ratio = f"{n['wall_s'] / o['wall_s']:.2f}" if n and o else "-"
        ratio_opt = f"{n['optimize_s'] / o['optimize_s']:.2f}" if n and o else "-"
        ratio_mu = f"{mu['wall_s'] / o['wall_s']:.2f}" if mu and o else "-"
        per = f"{1000.0 * n['parts'].get('association', 0.0) / n['detections']:.3f}" if n else "-"
        lines.append(f"| {size} | {ratio} | {ratio_opt} | {ratio_mu} | {per} |")
    (OUT / "scale.md").write_text("\n".join(lines) + "\n")
    (OUT / "scale.json").write_text(json.dumps(rows, indent=1) + "\n")
    _plot(rows, OUT / "scale.png")


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for method in METHODS:
        rs = sorted((r for r in rows if r["method"] == method), key=lambda r: r["detections"])
        if not rs:
            continue
        x = [r["detections"] for r in rs]
        ax.plot(x, [r["wall_s"] for r in rs], "o-", label=method)
        bx.plot(x, [r["peak_rss_mb"] for r in rs], "o-", label=method)
    xs = sorted({r["detections"] for r in rows})
    if len(xs) > 1:  # slope-1 guide: cost linear in the log's length
        base = min(r["wall_s"] for r in rows if r["detections"] == xs[0])
        ax.plot(xs, [base * x / xs[0] for x in xs], "k:", lw=1, label="linear")
    for a, ylabel in ((ax, "wall time of `npslam optimize` (s)"), (bx, "peak RSS (MB)")):
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("detections (tiles S = 1, M = 10, L = 100)")
        a.set_ylabel(ylabel)
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    fig.suptitle("optimize cost against the log's size (tiles preset, seed 0)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

"""`make bench`: timings of the hot paths on the paper's simulation (seed 0), whole `npslam optimize`
processes (np-graph against the published rules, mu2016) and the tiled scene (np-graph against the
oracle). benchmarks/conftest.py writes the timings and ratios to runs/bench/summary.md."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import SHARED_DATA, npslam_command  # tests/helpers.py
from pydantic import ValidationError

from npslam_cli.config import NpslamConfig, OptimizeConfig, SimulateConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.optimize import optimize, prepare, solve
from npslam_cli.core.optimize.associate import AssociationInput, associate
from npslam_cli.sources.simulate import simulate


@pytest.fixture(scope="module")
def log():
    return simulate(SimulateConfig(seed=0))


def test_bench_associate_from_fbf(benchmark, bench_record, log):
    """One association step (sweeps to convergence) from the FbF singletons."""
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    w, c = p.world(p.odometry)
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), True)
    inp = AssociationInput(w, c, p.label, p.score, ev, alpha, 1.0, -np.log(150.0), cfg.gate_chi2, True, p.frame_index)
    res = benchmark(associate, inp, np.arange(len(w)), cfg.max_sweeps)
    bench_record("associate step from FbF, paper seed 0")
    assert res.assignment.max() + 1 < len(w)


def test_bench_solve_oracle(benchmark, bench_record, log):
    """One gtsam LM solve of the true association (850 poses, 15 objects)."""
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    benchmark(solve, p, p.odometry, p.gt_object, cfg)
    bench_record("LM solve of the true association, paper seed 0")


@pytest.mark.parametrize("estimate", [True, False], ids=["noise-estimated", "noise-stated"])
def test_bench_np_graph(benchmark, bench_record, log, estimate):
    """The whole np-graph optimization, with the noise estimated from the data (the default) and with the stated
    noise trusted (target: the estimate costs at most 1.5x)."""
    cfg = OptimizeConfig(noise={"estimate": estimate})
    res = benchmark.pedantic(optimize, args=(log, log.odometry, cfg), rounds=3, iterations=1)
    bench_record(f"np-graph in-process, paper seed 0, noise {'estimated' if estimate else 'stated'}")
    assert len(res.objects) == 15


def test_bench_ingest_cabinet(benchmark, bench_record):
    """detect-ingest's back-projection of the 51 cabinet boxes (58 real TUM keyframes, threads over frames)."""
    from npslam_cli.config import IngestConfig
    from npslam_cli.sources.ingest.build import ingest

    cab = SHARED_DATA / "tum_fr3_cabinet_cubeslam"
    if not cab.is_dir():
        pytest.skip("../shared/data is not beside the checkout")
    cfg = IngestConfig(label="cabinet", odometry="groundtruth")
    res = benchmark.pedantic(ingest, args=(cab, cfg), kwargs={"intrinsics": "tum-fr3",
                             "groundtruth": cab / "truth_cam_poses.txt"}, rounds=3, iterations=1)
    bench_record("detect-ingest back-projection, TUM cabinet")
    assert res.summary["measurements_out"] == 51


@pytest.fixture(scope="module")
def paper_fbf(tmp_path_factory) -> Path:
    """The paper scene's seed-0 log and its fbf-init, written once."""
    from npslam_cli import pipeline

    root = tmp_path_factory.mktemp("bench-process")
    cfg = NpslamConfig(simulate=SimulateConfig(seed=0))
    pipeline.simulate(cfg, root / "log")
    pipeline.fbf_init(cfg, root / "log", root / "fbf")
    return root


@pytest.mark.parametrize("method", ["mu2016", "np-graph"])
def test_bench_optimize_process(benchmark, bench_record, paper_fbf, method):
    """A whole `npslam optimize` process (start-up, reading the log, the method, writing the map), paper seed 0."""
    out = paper_fbf / f"optimize-{method}"
    cmd = [*npslam_command(), "optimize", str(paper_fbf / "fbf"), str(out), "--method", method, "--force"]
    # one warm-up run each (the first process after the log was written pays the page cache), then 5 timed
    proc = benchmark.pedantic(subprocess.run, args=(cmd,), kwargs={"capture_output": True, "text": True},
                              rounds=5, iterations=1, warmup_rounds=1)
    assert proc.returncode == 0, proc.stderr[-2000:]
    bench_record(f"process {method}")
    assert (out / "objects.parquet").exists()


@pytest.fixture(scope="module")
def tiles_log():
    """The tiled scene, K = 10 copies (150 objects), seed 0; skipped while the preset does not exist."""
    try:
        cfg = SimulateConfig.model_validate({"preset": "tiles", "tiles": 10, "seed": 0})
    except ValidationError as exc:
        pytest.skip(f"no tiles preset in SimulateConfig yet ({exc.errors()[0]['msg']})")
    return simulate(cfg)


@pytest.mark.parametrize("method", ["oracle", "np-graph"])
def test_bench_tiles(benchmark, bench_record, tiles_log, method):
    """The whole optimization in-process on the tiled scene (target: np-graph within 5x the oracle's time)."""
    res = benchmark.pedantic(optimize, args=(tiles_log, tiles_log.odometry, OptimizeConfig(method=method)),
                             rounds=1, iterations=1)
    bench_record(f"tiles {method}")
    assert len(res.objects) > 0

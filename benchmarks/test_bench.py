"""`make bench`: timings of the hot paths on the paper's simulation (seed 0)."""

from __future__ import annotations

import numpy as np
import pytest

from npslam_cli.optimize.associate import AssociationInput, associate
from npslam_cli.class_model import dirichlet_prior, label_evidence
from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.optimize import optimize, prepare, solve
from npslam_cli.simulate import simulate


@pytest.fixture(scope="module")
def log():
    return simulate(SimulateConfig(seed=0))


def test_bench_associate_from_fbf(benchmark, log):
    """One association step (sweeps to convergence) from the FbF singletons."""
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    w, c = p.world(p.odometry)
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), True)
    inp = AssociationInput(w, c, p.label, p.score, ev, alpha, 1.0, -np.log(150.0), cfg.gate_chi2, True, None, p.frame_index)
    res = benchmark(associate, inp, np.arange(len(w)), cfg.max_sweeps)
    assert res.assignment.max() + 1 < len(w)


def test_bench_solve_oracle(benchmark, log):
    """One gtsam LM solve of the true association (850 poses, 15 objects)."""
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    benchmark(solve, p, p.odometry, p.gt_object, cfg)


def test_bench_np_graph(benchmark, log):
    """The whole np-graph optimization."""
    res = benchmark.pedantic(optimize, args=(log, log.odometry, OptimizeConfig()), rounds=1, iterations=1)
    assert len(res.objects) == 15


def test_bench_ingest_cabinet(benchmark):
    """detect-ingest's back-projection of the 51 cabinet boxes (58 real TUM keyframes, threads over frames)."""
    from pathlib import Path

    from npslam_cli.config import IngestConfig
    from npslam_cli.ingest.build import ingest

    cab = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum_fr3_cabinet_cubeslam"
    if not cab.is_dir():
        pytest.skip("../shared/data is not beside the checkout")
    cfg = IngestConfig(label="cabinet", odometry="groundtruth")
    res = benchmark.pedantic(ingest, args=(cab, cfg), kwargs={"intrinsics": "tum-fr3",
                             "groundtruth": cab / "truth_cam_poses.txt"}, rounds=3, iterations=1)
    assert res.summary["measurements_out"] == 51

"""Baseline `mu2016`: the association rules of the authors' published code (placeholder)."""

from __future__ import annotations

import numpy as np

from npslam_cli.artifacts import MapResult
from npslam_cli.config import OptimizeConfig
from npslam_cli.optimize.baselines import run_ol
from npslam_cli.optimize.problem import Problem, Progress


def run_mu2016(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """Placeholder until the published rules land."""
    return run_ol(p, poses, cfg, progress)

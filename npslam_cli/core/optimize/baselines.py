"""The paper's baselines and the bound: ol (the FbF result), r-slam (one robust landmark per class),
nn (greedy nearest neighbour with chi-square gating) and oracle (the true association)."""

from __future__ import annotations

import time

import numpy as np
from scipy.stats import chi2

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.optimize.problem import Problem, solve, solve_incremental
from npslam_cli.core.optimize.tables import finish, iteration_frames, record, tables
from npslam_cli.errors import MethodError
from npslam_cli.io.artifacts import MapResult
from npslam_cli.progress import Progress


def fbf_objects(p: Problem, poses: np.ndarray) -> dict[int, np.ndarray]:
    """Frame-by-frame: every measurement is its own object at x_t * o_i."""
    w, _ = p.world(poses)
    return {i: w[i] for i in range(len(w))}


def run_ol(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """Open loop: dead reckoning and one object per detection (the FbF result)."""
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    assign = np.arange(len(p.det), dtype=np.int64)
    locs = fbf_objects(p, poses)
    pose_df, obj_df, assoc = tables(p, poses, assign, locs, {}, alpha, ev)
    history: list[dict[str, float]] = []
    record(history, 0, len(obj_df), len(assign), 0.0, 0.0, 0)
    return finish(p, poses, assign, locs, {}, alpha, ev, "ol", history, [iteration_frames(0, assoc, obj_df, pose_df)])



def _single_solve(p: Problem, poses: np.ndarray, assign: np.ndarray, cfg: OptimizeConfig, method: str,
                  robust: str | None = None, incremental: bool = False) -> MapResult:
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    t0 = time.perf_counter()
    if incremental:
        # the incremental start, and batch LM from the initial poses: the same association and noise, so the
        # lower graph error is the better basin (either can land in a worse one)
        sol = solve_incremental(p, poses, assign, cfg)
        batch = solve(p, poses, assign, cfg)
        sol = batch if batch.error < sol.error else sol
        p.last_solution = sol
    else:
        sol = solve(p, poses, assign, cfg, robust)
    poses, locs, err = sol.poses, sol.locations, sol.error
    history: list[dict[str, float]] = []
    pose_df, obj_df, assoc = tables(p, poses, assign, locs, {}, alpha, ev)
    record(history, 1, len(obj_df), int((assign >= 0).sum()), err, time.perf_counter() - t0, 0)
    return finish(p, poses, assign, locs, {}, alpha, ev, method, history, [iteration_frames(1, assoc, obj_df, pose_df)],
                  sol.noise)


def run_r_slam(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """Robust SLAM: every measurement of a class tied to that class's one landmark by a robust kernel."""
    return _single_solve(p, poses, p.label.astype(np.int64) - 1, cfg, "r-slam", cfg.robust_kernel)


def run_oracle(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """The true association (gt_object; -1 = false positive, left out)."""
    if p.gt_object is None:
        raise MethodError("the oracle needs a log with a gt_object column (true object of each measurement)")
    # built incrementally, then refined by batch LM: the true association's optimum even where batch LM
    # from dead reckoning would start outside its basin (long logs)
    return _single_solve(p, poses, p.gt_object.astype(np.int64), cfg, "oracle", incremental=True)


def run_nn(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """Greedy nearest neighbour in time order with a chi-square gate and matching labels, then one solve."""
    w, c = p.world(poses)
    thresh = chi2.ppf(cfg.gate_chi2, p.dim)
    means: list[np.ndarray] = []
    sizes: list[int] = []
    sums: list[np.ndarray] = []
    csum: list[np.ndarray] = []
    labels: list[int] = []
    assign = np.full(len(w), -1, dtype=np.int64)
    for i in np.argsort(p.frame_index, kind="stable"):
        best = -1
        if means:
            mu = np.array(means)
            cnt = np.array(sizes, dtype=float)
            S = c[i][None] + np.array(csum) / cnt[:, None, None] ** 2
            r = w[i][None] - mu
            m2 = np.einsum("ki,kij,kj->k", r, np.linalg.inv(S), r)
            m2[np.array(labels) != p.label[i]] = np.inf
            j = int(np.argmin(m2))
            if m2[j] <= thresh:
                best = j
        if best < 0:
            means.append(w[i].copy())
            sums.append(w[i].copy())
            csum.append(c[i].copy())
            labels.append(int(p.label[i]))
            sizes.append(1)
            best = len(means) - 1
        else:
            sums[best] += w[i]
            csum[best] += c[i]
            sizes[best] += 1
            means[best] = sums[best] / sizes[best]
        assign[i] = best
    return _single_solve(p, poses, assign, cfg, "nn")

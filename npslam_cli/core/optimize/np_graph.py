"""np-graph: the nonparametric pose graph (docs/method.md, steps 0-4 and the levels), built to survive drift,
perceptual aliasing and long logs.

The objective is the paper's: the CRP prior over associations, the Dirichlet-categorical class
evidence with label 0 for "no object", and the graph likelihood. It is maximised in levels,
each one a named step below and recorded as one iteration:

0. fbf_init                 every detection its own object, dead-reckoned poses
1. build_tracklets          detections to tracklets within passes (drift there is small)
2. associate_incremental    tracklets to objects in time order on an ISAM2 graph, gated by the
                            relative (joint-marginal) uncertainty, loop closures taken only as
                            jointly consistent groups (closures.decide)
3+. refine                  the paper's alternation on the whole log: solve, undo_inconsistent (a pass that
                            no longer fits its object after the solve is detached), merge_duplicates,
                            associate (single-detection CRP sweeps), class_posterior,
                            prune_false_positives; until no assignment changes and the noise its passes
                            show (estimate_with_closures on the settled association) is the one it used
The final map is the Gaussian MAP given the final association. When the noise proved above the stated, steps 1-3+
run again on the log played backwards (orders.py) and the answer of higher evidence is kept (evidence.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.graph.held import _HELD, _REMEDIES, Held, collect_held
from npslam_cli.core.optimize.associate import AssociationInput, associate, compact, n_moved, same_partition
from npslam_cli.core.optimize.baselines import fbf_objects
from npslam_cli.core.optimize.components import refine_odometry
from npslam_cli.core.optimize.evidence import Answer, compare
from npslam_cli.core.optimize.incremental import associate_incremental
from npslam_cli.core.optimize.joint_merges import merge_jointly
from npslam_cli.core.optimize.noise import NoiseEstimate, agree, estimate_noise, estimate_with_closures, stated_noise, with_noise
from npslam_cli.core.optimize.orders import noise_forward, played_backwards, poses_forward, to_forward
from npslam_cli.core.optimize.problem import Problem, Solution, extent_prior, solve
from npslam_cli.core.optimize.refine import DuplicatePair, keep_flags, merge_duplicates, prune_false_positives
from npslam_cli.core.optimize.tables import finish, iteration_frames, record, tables
from npslam_cli.core.optimize.tracklets import Tracklets, build_tracklets
from npslam_cli.core.optimize.verify import undo_inconsistent, weigh_passes
from npslam_cli.io.artifacts import MapResult
from npslam_cli.progress import Progress

ASSOCIATION_ROUNDS = 2  # the incremental association is made again at most this often with a corrected noise
OVERCONFIDENT = 0.1  # ... when the noise its loop closures show is above the one it was made with by more than this
#                      (a model too sure of its noise splits objects and commits wrong loop closures: hard, 1.5x noise,
#                      seed 2, made at 0.84x the rotation noise its closures show, merged two objects and bent the
#                      trajectory past dead reckoning; a cautious one does not) ...
REASSOCIATE = 0.2  # ... or below it by more than this
REFIT = 0.2  # the settled refinement goes on when its passes show a measurement noise off by more than this
UNDERSTATED = 0.25  # an estimate above the stated by more than this (issue 19's tolerance): the first decisions were
#                     overconfident, so the log is searched in both orders (orders "auto") and tried for joint merges
GRAPH_ROUNDS = 4  # the final map's odometry noise from its own residuals, solved again at most this often ...
RESOLVE = 0.05  # ... while it moves by more than this
JOINT_ROUNDS = 2  # joint merges tried on a settled association at most this often (where UNDERSTATED holds)
ROBUST_ROUNDS = 10  # the passes' weights (`_robust_passes`) reweighed at most this often


class _History:
    """Per-iteration records and tables (Figure 3 draws them)."""

    def __init__(self, p: Problem, alpha: np.ndarray, ev: np.ndarray) -> None:
        self.p, self.alpha, self.ev = p, alpha, ev
        self.rows: list[dict[str, float]] = []
        self.tabs: list = []

    def add(self, poses: np.ndarray, assign: np.ndarray, locs: dict[int, np.ndarray], keep: dict[int, bool],
            err: float, seconds: float, changed: int) -> None:
        p_df, o_df, a_df = tables(self.p, poses, assign, locs, keep, self.alpha, self.ev)
        record(self.rows, len(self.rows), len(o_df), int((a_df["object"] >= 0).sum()), err, seconds, changed)
        self.tabs.append(iteration_frames(len(self.tabs), a_df, o_df, p_df))


def _locations(p: Problem, poses: np.ndarray, assign: np.ndarray, solved: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Solved locations, and the mean world point for objects left out of the graph."""
    w, _ = p.world(poses)
    locs = dict(solved)
    for k in np.unique(assign[assign >= 0]).tolist():
        if k not in locs:
            v = np.zeros(3)
            v[: p.dim] = w[assign == k].mean(axis=0)
            locs[k] = v
    return locs


@dataclass
class _Found:
    """What a search (steps 1-3+) ends with: the association, its inliers' flags, the noise it settled on, the
    passes, the problem with that noise and the last solve (`reuse`: it is the final association's own)."""

    p: Problem
    noise: NoiseEstimate
    passes: np.ndarray
    assign: np.ndarray
    keep: dict[int, bool]
    poses: np.ndarray
    sol: Solution | None = None
    reuse: bool = False


def run_np_graph(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, progress: Progress | None = None) -> MapResult:
    """The nonparametric pose graph (see the module docstring)."""
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    n = len(p.det)
    hist = _History(p, alpha, ev)
    # 0. frame by frame
    assign = np.arange(n, dtype=np.int64)
    hist.add(poses, assign, fbf_objects(p, poses), {}, 0.0, 0.0, 0)
    if n == 0:
        return finish(p, poses, assign, {}, {}, alpha, ev, "np-graph", hist.rows, hist.tabs)
    w0, _ = p.world(poses)
    cfg, log_p0 = extent_prior(w0, cfg)
    stated = p
    found = _search(p, poses, cfg, ev, alpha, log_p0, hist, progress)
    t0 = time.perf_counter()
    q, sol, noise = _final_map(stated, found, cfg)
    search: dict[str, object] = {"order": "forward"}
    if cfg.noise.estimate and p.track_shared is None and noise.estimated and (
            cfg.noise.orders == "both" or (cfg.noise.orders == "auto" and noise.above_stated(UNDERSTATED))):
        try:  # (an optional second search: gtsam failing in it leaves the first answer standing)
            other, held = _played_backwards(stated, poses, cfg, ev, alpha, log_p0, progress)
            q_b, sol_b, noise_b = _final_map(stated, other, cfg)
            e_f, e_b = compare(stated, [Answer(f.assign, prune_false_positives(f.assign, f.keep), f.passes, s.poses, nn)
                                        for f, s, nn in ((found, sol, noise), (other, sol_b, noise_b))], cfg, ev, alpha, log_p0)
        except RuntimeError as exc:
            search = {"order": "forward", "backward": f"failed: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"}
        else:
            search = {"order": "forward", "log_evidence": {"forward": round(e_f, 3), "backward": round(e_b, 3)}}
            if e_b > e_f + cfg.closure_log_odds:  # the other order's answer only when clearly better (100:1), as any decision
                changed = n_moved(found.assign, other.assign)
                found, q, sol, noise = other, q_b, sol_b, noise_b
                search["order"] = "backward"
                if (outer := _HELD.get()) is not None:
                    outer.extend(held)
    locs = _locations(q, sol.poses, found.assign, sol.locations)
    last = hist.rows.pop()  # the last iteration's row now holds the final map (and keeps its count of changes, or
    hist.tabs.pop()  # the detections the other order's answer moved)
    hist.add(sol.poses, found.assign, locs, found.keep, sol.error, last["seconds"] + time.perf_counter() - t0,
             changed if search["order"] == "backward" else int(last["n_changed"]))
    result = finish(q, sol.poses, found.assign, locs, found.keep, alpha, ev, "np-graph", hist.rows, hist.tabs)
    result.noise = {**noise.as_dict(), "search": search}
    return result


def _played_backwards(stated: Problem, poses: np.ndarray, cfg: OptimizeConfig, ev: np.ndarray, alpha: np.ndarray,
                      log_p0: float, progress: Progress | None) -> tuple[_Found, list[Held]]:
    """The search on the log played backwards (orders.py), its answer in the forward problem's rows and frames, and
    the variables its graphs held, named as the forward problem names them."""
    back, back_poses, perm = played_backwards(stated, poses)
    with collect_held(_REMEDIES.get()) as held:
        b = _search(back, back_poses, cfg, ev[perm], alpha, log_p0, None, progress)
    noise = noise_forward(b.noise)
    passes = to_forward(b.passes, perm)
    last = len(stated.odometry) - 1
    held = [replace(h, index=last - h.index if h.kind == "x" else h.index,
                    rows=None if h.rows is None else np.sort(perm[h.rows])) for h in held]
    return _Found(with_noise(stated, noise, passes), noise, passes, to_forward(b.assign, perm), b.keep,
                  poses_forward(b.poses, poses[0])), held


def _search(p: Problem, poses: np.ndarray, cfg: OptimizeConfig, ev: np.ndarray, alpha: np.ndarray, log_p0: float,
            hist: _History | None, progress: Progress | None) -> _Found:
    """Steps 1-3+ (the module docstring) from dead-reckoned `poses`; each level recorded in `hist` when given."""
    n = len(p.det)
    dead_reckoning, stated = poses, p
    fits: dict[tuple[bytes, bytes, bytes, int, float], NoiseEstimate] = {}

    def closures(assign: np.ndarray, tr: Tracklets, noise: NoiseEstimate) -> NoiseEstimate:  # (once per association)
        key = (compact(assign).tobytes(), (assign >= 0).tobytes(), tr.of.tobytes(), noise.frame_offset, noise.offset_gain)
        if key not in fits:
            fits[key] = estimate_with_closures(stated, dead_reckoning, tr, assign, cfg, noise.frame_offset, noise.offset_gain)
        return fits[key]

    # 1. tracklets (and the noise they show, iterated with them: noise.estimate_noise)
    t0 = time.perf_counter()
    if cfg.noise.estimate and p.track_shared is None:
        p, noise, tr = estimate_noise(p, poses, ev, alpha, cfg, log_p0)
    else:  # a bearing log's placed rays scatter as their tracks were triangulated, not as their noise is
        noise = stated_noise(p, "optimize.noise.estimate is off" if p.track_shared is None else
                             "not estimated on a bearing log: the noise is its rays' (core.bearings)")
        tr = build_tracklets(p, poses, ev, alpha, cfg.dp_concentration, log_p0, cfg.gate_chi2, cfg.pass_gap, cfg.soft_counts)
    assign = tr.of.copy()
    keep = keep_flags(assign, ev, alpha, cfg)
    if hist is not None:
        hist.add(poses, assign, _locations(p, poses, assign, {}), keep, 0.0, time.perf_counter() - t0,
                 n_moved(np.arange(n), assign))
    # 2. tracklets to objects, incrementally (with the noise its loop closures show, when it differs: again)
    t0 = time.perf_counter()
    inc = associate_incremental(p, poses, tr, ev, alpha, cfg, log_p0, progress)
    for _ in range(ASSOCIATION_ROUNDS if noise.estimated else 0):
        again = closures(inc.assign, tr, noise)
        if not again.estimated:
            break
        settled = agree(again, noise, REASSOCIATE, above=OVERCONFIDENT)
        noise = replace(again, rounds=noise.rounds + 1)
        p = with_noise(stated, noise, tr.of)
        if settled:
            break
        tr = build_tracklets(p, poses, ev, alpha, cfg.dp_concentration, log_p0, cfg.gate_chi2, cfg.pass_gap, cfg.soft_counts)
        p = with_noise(stated, noise, tr.of)  # the looks are the new tracklets
        inc = associate_incremental(p, poses, tr, ev, alpha, cfg, log_p0, progress)
    assign, poses = inc.assign, inc.poses
    keep = keep_flags(assign, ev, alpha, cfg)
    if hist is not None:
        hist.add(poses, assign, _locations(p, poses, assign, inc.locations), keep, 0.0, time.perf_counter() - t0,
                 n_moved(tr.of, assign))
    # 3+. batch refinement: solve, merge, re-associate, class posterior, prune
    sol: Solution | None = None
    settled = moved = False
    refits = joint = 0
    rejoined: bytes | None = None  # the settled association a joint merge left
    seen = {_state(assign, keep)}
    prev = assign
    for it in range(3, cfg.max_iters + 1):  # iterations 0-2 were the levels above
        if progress:
            progress("refine", it, cfg.max_iters)
        t0 = time.perf_counter()
        sol = solve(p, poses, prune_false_positives(assign, keep), cfg)
        poses = sol.poses
        prev, prev_keep = assign.copy(), keep
        assign, undone = undo_inconsistent(p, sol, assign, tr.of, cfg.local_sigma, cfg.undo_p,
                                           prune_false_positives(assign, keep) >= 0)
        blocked: list[DuplicatePair] = []  # merges the frames two objects share kept from it, for a solve
        assign, merged = merge_duplicates(p, sol, assign, keep, ev, alpha, cfg, log_p0, tr.of, blocked)
        moved = bool(undone or merged)
        if moved:  # the single detections are decided on a solve that has seen what moved
            sol = solve(p, poses, prune_false_positives(assign, keep_flags(assign, ev, alpha, cfg)), cfg)
            poses = sol.poses
        w, c = p.world(poses, shared=True)
        inp = AssociationInput(w, c, p.label, p.score, ev, alpha, cfg.dp_concentration, log_p0, cfg.gate_chi2,
                               cfg.soft_counts, p.frame_index if cfg.one_detection_per_frame else None,
                               None if p.graph_cov is None else p.world(poses, factors=True)[1])
        assign = associate(inp, assign, cfg.max_sweeps).assignment
        keep = keep_flags(assign, ev, alpha, cfg)
        if hist is not None:
            hist.add(poses, assign, _locations(p, poses, assign, sol.locations), keep, sol.error,
                     time.perf_counter() - t0, n_moved(prev, assign))
        if same_partition(prev, assign):
            settled = _same_inliers(prev, prev_keep, assign, keep)
            # merges that hold only together (joint_merges.py), tried on `prev` (same partition) where the first
            # decisions had a model tighter than the data (the trials are whole-map solves); on any log, the merges
            # that only the frames the two objects share kept from merge_duplicates on this solve
            together = not noise.estimated or noise.above_stated(UNDERSTATED)
            if settled and joint < JOINT_ROUNDS and (together or (blocked and not moved)):
                joint += 1
                base = solve(p, poses, prune_false_positives(prev, prev_keep), cfg) if moved else sol
                trial, merged = merge_jointly(p, base, prev, prev_keep, ev, alpha, cfg, log_p0, tr.of, None if together else blocked)
                if merged:
                    rejoined = _state(assign, keep)
                    assign, settled = trial, False
                    keep = keep_flags(assign, ev, alpha, cfg)
                    seen.add(_state(assign, keep))
                    continue
            if settled and noise.estimated and refits < ASSOCIATION_ROUNDS:
                again = _measurements_again(closures(prune_false_positives(assign, keep), tr, noise), noise)
                if not agree(again, noise, REFIT):  # the measurements' noise its passes show is another
                    noise, refits, settled = again, refits + 1, False
                    p = with_noise(stated, noise, tr.of)
                    seen = {_state(assign, keep)}
                    continue
            break
        state = _state(assign, keep)
        if state == rejoined:  # the refinement undid a joint merge: it settles there again, with no more tries
            rejoined, joint = None, JOINT_ROUNDS
            continue
        if state in seen:  # back in an association it has been in: a cycle, with no fixed point
            break
        seen.add(state)
    reuse = sol is not None and settled and not moved
    return _Found(p, noise, tr.of, assign, keep, poses, _relabelled(sol, prev, assign) if sol is not None and reuse
                  else None, reuse)


def _final_map(stated: Problem, f: _Found, cfg: OptimizeConfig) -> tuple[Problem, Solution, NoiseEstimate]:
    """The map: the Gaussian MAP given the search's association (its last solve's, when nothing changed after it),
    with the odometry's noise from the solved graph's residuals. The problem it was solved on, the map, the noise."""
    p, noise = f.p, f.noise
    inliers = prune_false_positives(f.assign, f.keep)
    sol = f.sol if f.sol is not None and f.reuse else solve(p, f.poses, inliers, cfg)
    q, sol = _robust_passes(p, sol, inliers, f.passes, cfg)
    # (read on a graph that weighs the measurements as they scatter, where their noise is merely overstated)
    scattered = noise.estimated and noise.merely_overstated() and p.graph_cov is None
    steps = None
    for _ in range(GRAPH_ROUNDS if noise.estimated else 0):  # the odometry's noise from the solved graph's residuals
        r = with_noise(stated, noise, f.passes, as_scattered=True) if scattered else p
        final, steps = refine_odometry(noise, solve(r, sol.poses, inliers, cfg).graph if scattered else sol.graph,
                                       r.sigma_xy, r.sigma_theta, cfg.noise.estimate_bound, steps)
        close = agree(final, noise, RESOLVE)
        noise = final  # (when close, within RESOLVE of the noise the map was solved with)
        if close:
            break
        p = with_noise(stated, noise, f.passes)
        q, sol = _robust_passes(p, solve(p, sol.poses, inliers, cfg), inliers, f.passes, cfg)  # again, with that noise
    return q, sol, noise


def _robust_passes(p: Problem, sol: Solution, inliers: np.ndarray, passes: np.ndarray,
                   cfg: OptimizeConfig) -> tuple[Problem, Solution]:
    """With an error a pass shares (looks.py), the map solved again with each pass weighed by how well its mean fits
    its object (`verify.weigh_passes`), until the weights settle: that error is heavy-tailed (a detector's view of
    the far side of a chair is not a Gaussian draw about its view of the near side), and one pass that is far off
    must not bend the trajectory. The weighted problem and its solution (the same ones without such an error)."""
    if p.graph_cov is None:
        return p, sol
    q, last = p, None
    for _ in range(ROBUST_ROUNDS):
        q, w = weigh_passes(p, sol, inliers, passes)
        sol = solve(q, sol.poses, inliers, cfg)
        if last is not None and float(np.max(np.abs(w - last))) < 0.01:
            break
        last = w
    return q, sol


def _measurements_again(again: NoiseEstimate, noise: NoiseEstimate) -> NoiseEstimate:
    """`noise` with the measurements' components (each class's scale, the error a pass shares) fitted again on the
    pairs of a settled association (`estimate_with_closures`): the refinement joins passes the incremental level
    left apart, and their pairs are what shows the error a pass shares (the kitchen with drift: 80 pairs after step
    2, the component not supported at 0.37 standard errors per estimate; after the refinement 0.19). The odometry
    stays the solved graph's business (`refine_odometry`). `again`: that fit."""
    if not again.estimated:
        return noise
    return replace(noise, meas_sigma=again.meas_sigma, class_meas_sigma=again.class_meas_sigma,
                   class_scale=again.class_scale, look_scale=again.look_scale, clearly_below=again.clearly_below,
                   rounds=noise.rounds + 1)


def _state(assign: np.ndarray, keep: dict[int, bool]) -> bytes:
    """An association and the measurements it leaves in the graph, as a key (object ids do not matter)."""
    return np.concatenate([compact(assign), prune_false_positives(assign, keep) >= 0]).tobytes()


def _same_inliers(a: np.ndarray, keep_a: dict[int, bool], b: np.ndarray, keep_b: dict[int, bool]) -> bool:
    """Two associations of one partition leave the same measurements in the graph."""
    return bool(np.array_equal(prune_false_positives(a, keep_a) >= 0, prune_false_positives(b, keep_b) >= 0))


def _relabelled(sol: Solution, before: np.ndarray, after: np.ndarray) -> Solution:
    """A solution under the ids of an equal partition."""
    _, first = np.unique(after, return_index=True)
    old_of = {int(after[i]): int(before[i]) for i in first}
    locs = {k: sol.locations[o] for k, o in old_of.items() if o in sol.locations}
    return Solution(sol.poses, locs, sol.error, sol.graph)

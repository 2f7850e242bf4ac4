"""Merges that hold only together: the refinement's last move, once its association has settled.

`merge_duplicates` scores each pair of objects on the solved map, linearised: log N(r; 0, S) with S their
relative marginal. When the odometry is noisier than the map first assumed, a stretch of the trajectory can settle
in a wrong basin: its re-observations of two mapped objects became two new objects, the stretch bends to fit them,
and on the bent map each pair is 1 m apart with a relative sigma of 0.1 m (hard preset, odometry at twice the
stated noise, seed 0: two cups). Either merge alone raises the graph error by 37; both together lower it, and the
stretch comes back to within 0.35 m of the truth from 1.1 m. A linearised test cannot see that; a solve can.

So a few pairs the path bound allows but the linearised test refused (`DuplicatePair.reach` above
`closure_log_odds`, log odds below it or frames in common, up to `MAX_SHARED`) are tried: each is merged and the map
solved again, then the merges that solved map shows (the linearised test again) are added and solved, up to
`GROUP_ROUNDS` times. In a frame both objects have a detection in, the one object can explain one of them: both are
released, and on the first solve the merged object takes back the one it explains best, when that beats its being
a new object (`_given_back`; on the merged map, where a corrected stretch shows which one is the object's), then the
map is solved again. The group's log odds against the settled map is

    -(E_group - E_settled) + sum over its merges [-1/2 log |2 pi S| - log p0 + CRP + class]
                           + sum over released detections [log beta + log p0 + 1/2 log |2 pi R_i|]

(E the graph's error, 1/2 the whitened squared residuals: the merges' quadratic terms are the error itself, not
their linearisation; a released detection is a new object's, a new table anywhere, instead of its Gaussian). The best group whose
log odds exceed `closure_log_odds` is taken; the refinement goes on from it, so `undo_inconsistent` and the next
sweeps check it like any other decision.

The trials are whole-map solves (at 10k detections, 3 of them cost as much as the oracle's whole solve), so they are
made only where the noise estimate proved the log's noise above the stated (`NoiseEstimate.above_stated`, the rule
of the second search; or where the noise is not estimated): a wrong basin is the work of a first pass whose model
was tighter than the data. In a sweep of 100 cells (4 presets, seeds 0-4, noise at 1, 1.5 and 2x) every group taken
was on a log whose odometry was drawn at twice the stated noise.

On any log, the pairs that `merge_duplicates` found blocked on the settled map's solve are tried the same way: its
linearised test takes them, but the two objects have detections in a frame or two in common (a false positive near
one of them that joined it, in a frame where the other was seen too), and one object makes one detection per frame.
They are rare (none on the presets' seeds 0-4 at the stated noise); the hard preset's seed 15 at its stated noise has
one, a cup's late pass, whose merge takes its map from 16 objects to the true 15 and its ATE from 1.36 to 0.99x the
oracle's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.optimize.problem import Problem, Solution, solve
from npslam_cli.core.optimize.refine import MAX_SHARED, DuplicatePair, duplicate_pairs, keep_flags, prune_false_positives, take_merges
from npslam_cli.core.optimize.scores import log_gauss
from npslam_cli.timing import timed

TRIALS = 3  # seed pairs tried per settled association, the most plausible first (their `reach`)
GROUP_ROUNDS = 3  # merges the re-solved map shows, added and solved again at most this often


@dataclass(frozen=True)
class Group:
    """A tried group of merges: the association with them, its log odds against the settled map, its merges."""

    assign: np.ndarray
    log_odds: float
    merges: int


def _merge(assign: np.ndarray, p: Problem, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """`assign` with b's detections given to a; in a frame both have a detection in, those detections are released
    (each its own new object, until `_given_back`). Returns it and the released."""
    out = assign.copy()
    rows_a, rows_b = np.flatnonzero(assign == a), np.flatnonzero(assign == b)
    shared = np.intersect1d(p.frame_index[rows_a], p.frame_index[rows_b])
    released = np.concatenate([rows_a, rows_b])[np.isin(p.frame_index[np.concatenate([rows_a, rows_b])], shared)]
    out[rows_b] = a
    out[released] = int(assign.max()) + 1 + np.arange(len(released))
    return out, released


def _given_back(p: Problem, s: Solution, released: np.ndarray, a: int, log_p0: float, beta: float) -> np.ndarray:
    """The released detections the merged object `a` takes back on the solve `s` of the trial: in each frame, the
    one it explains best, when that beats its being a new object, log N(w_i - l_a; 0, R_i) > log beta + log p0
    (its factor's covariance R_i; the merged object's place now, with the stretch the merge corrected). None of them when
    the merged object left the solve (what the release left of it too few measurements, or pruned)."""
    if a not in s.locations:
        return released[:0]
    d = p.dim
    w, c = p.world(s.poses, factors=True)
    gain = log_gauss(w[released, :d] - s.locations[a][:d], c[released][:, :d, :d]) - (np.log(beta) + log_p0)
    frames = p.frame_index[released]
    order = np.lexsort((-gain, frames))  # by frame, the best first
    first = np.r_[True, np.diff(frames[order]) != 0]
    best = order[first]
    return np.sort(released[best[gain[best] > 0.0]])


def _prior_terms(q: DuplicatePair) -> float:
    """A merge's log odds without its quadratic term: -1/2 log |2 pi S| - log p0 + CRP + class."""
    return q.log_odds + 0.5 * float(q.r @ np.linalg.solve(q.S, q.r))


def _released_terms(p: Problem, released: np.ndarray, log_p0: float, beta: float) -> float:
    """Each released detection a new object's (a new table of the CRP, beta; anywhere, p0) instead of its
    Gaussian's normaliser (its quadratic term leaves the graph error with it)."""
    d = p.dim
    covs = p.factor_covs[released][:, :d, :d]
    return float(np.sum(np.log(beta) + log_p0 + 0.5 * np.linalg.slogdet(2.0 * np.pi * covs)[1]))


def _try(p: Problem, sol: Solution, assign: np.ndarray, seed: DuplicatePair, ev: np.ndarray, alpha: np.ndarray,
         cfg: OptimizeConfig, log_p0: float, passes: np.ndarray) -> Group:
    """The group a seed pair leads to (module docstring): the detections of the frames the two share released, and
    on the first solve, those the one object explains given back to it (`_given_back`) and solved again."""
    trial, released = _merge(assign, p, seed.a, seed.b)
    prior = _prior_terms(seed)
    merges, round_, back = 1, 0, False
    while True:
        keep = keep_flags(trial, ev, alpha, cfg)
        s = solve(p, sol.poses, prune_false_positives(trial, keep), cfg)
        if not back and len(released):
            back = True
            taken_back = _given_back(p, s, released, seed.a, log_p0, cfg.dp_concentration)
            if len(taken_back):
                trial[taken_back] = seed.a
                released = np.setdiff1d(released, taken_back)
                continue
        if round_ == GROUP_ROUNDS:
            break
        round_ += 1
        trial, taken = take_merges(trial, duplicate_pairs(p, s, trial, keep, ev, alpha, cfg, log_p0, passes),
                                   cfg.closure_log_odds)
        prior += sum(_prior_terms(q) for q in taken)
        merges += len(taken)
        if not taken:
            break
    score = prior + _released_terms(p, released, log_p0, cfg.dp_concentration)
    return Group(trial, score - (s.error - sol.error), merges)


@timed("moves")
def merge_jointly(p: Problem, sol: Solution, assign: np.ndarray, keep: dict[int, bool], ev: np.ndarray,
                  alpha: np.ndarray, cfg: OptimizeConfig, log_p0: float, passes: np.ndarray,
                  blocked: list[DuplicatePair] | None = None) -> tuple[np.ndarray, int]:
    """The settled association with the best group of merges that hold together (module docstring), and how many
    merges it made (0: the association as it was). Given `blocked` (the pairs `merge_duplicates` found blocked on
    this solve), only those are tried: the merges the linearised test takes but for the frames the two share."""
    candidates = blocked
    if candidates is None:  # the pairs the linearised test refused, or that share a frame
        pairs = duplicate_pairs(p, sol, assign, keep, ev, alpha, cfg, log_p0, passes, MAX_SHARED)
        candidates = [q for q in pairs if q.log_odds <= cfg.closure_log_odds or q.shared]
    seeds = sorted(candidates, key=lambda q: (-q.reach, q.a, q.b))[:TRIALS]
    best: Group | None = None
    for q in seeds:
        g = _try(p, sol, assign, q, ev, alpha, cfg, log_p0, passes)
        if g.log_odds > cfg.closure_log_odds and (best is None or g.log_odds > best.log_odds):
            best = g
    return (assign, 0) if best is None else (best.assign, best.merges)

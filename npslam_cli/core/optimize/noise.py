"""Noise estimated from the data (`optimize.noise.estimate`): what a log states about its noise is a starting
point, not a fact. A real detector's centroid noise and a real odometry's drift are on nobody's box, and a model
that is overconfident splits objects (measurements noisier than stated) or takes wrong loop closures (odometry
noisier than stated).

The evidence is the detections that are almost surely of one object: two detections i, j of one tracklet (a
short pass, `tracklets.build_tracklets`), or of consecutive passes of one object, differ in the world (under
dead reckoning) by their two measurement errors and the odometry's drift between their frames a < b:

    cov(w_j - w_i) = s_c(i) C_i + s_c(j) C_j + v_xy (b - a) I + v_theta sum_{k=a}^{b-1} (|l - p_k|^2 I - (l - p_k)(l - p_k)^T)

C_i is the stated world covariance of detection i, s_c the variance scale of its class, v_xy and v_theta the
per-step odometry variances (translation, rotation: a heading error at step k turns everything later about
p_k; first order), l the object's position. The covariance is linear in the variance components
(s_1..s_C, v_xy, v_theta), so their maximum (composite) likelihood is found by Fisher scoring, theta <- F^-1 q
(the iterated MINQUE / REML fixed point), over pairs at lags 1, 2, 4, ... of each tracklet, trimmed at the
chi-square 0.999 bound (a wrong pairing must not inflate the noise). Tracklets are built with the noise they
estimate, so the two are iterated until they agree: a gate too narrow for the true noise cuts a tracklet's
tail and biases the estimate low; the next round's wider gate lets it back.

A clock error between the detections and the poses is found with the tracklets too (`clock.py`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.optimize.clock import estimate_frame_offset, shift_frames
from npslam_cli.core.optimize.looks import look_component, look_factor_covariances, look_shared_covariances
from npslam_cli.core.optimize.pairs import closure_pairs, drift_components, in_time_order, tracklet_pairs
from npslam_cli.core.optimize.problem import Problem, track_factor_covariances
from npslam_cli.core.optimize.scores import chi2
from npslam_cli.core.optimize.tracklets import Tracklets, build_tracklets

MIN_PAIRS = 30  # fewer than this and the stated noise is kept
MIN_CLASS_PAIRS = 60  # a class with fewer pairs shares the pooled measurement scale
TRIM = 0.999  # pairs beyond this chi-square bound are left out of a fit (wrong pairings)
CONVERGED = 0.15  # tracklets built with a noise this close (relative, every sigma) to their estimate are kept: the
# 0.999 gate then cuts at most a chi-square 0.995 of the true noise (a 15 % wider noise moves 13.8 to 10.4)
MAX_RSE = 0.35  # an odometry component whose relative standard error exceeds this is not supported by the data
LOOK_ROOM = 0.2  # an error a pass shares is looked for in a log whose scatter within passes (the median over its
# measurements) holds at most this share of the stated variance: most of the stated noise is not in it
OVERSTATED = 0.64  # a class whose variance scale is at most this (its sigma 0.8 of the stated) is overstated enough
# for the odometry's components to weigh it as it scatters (`merely_overstated`); at the stated noise the class scales
# come out as low as 0.85 (aliasing seed 8: chairs 0.89, screens 0.85), and weighing those moved sigma_xy 1.10 -> 1.24x


@dataclass(frozen=True)
class NoiseEstimate:
    """What the data says about the noise, next to what the log stated (sigmas: m, rad; per step for odometry)."""

    stated_meas_sigma: float  # median over measurements of sqrt(trace(C) / d) of the stated covariance
    meas_sigma: float  # the same with the estimated scale
    class_meas_sigma: dict[str, float]  # per class with enough data
    stated_odom_sigma_xy: float
    stated_odom_sigma_theta: float
    odom_sigma_xy: float
    odom_sigma_theta: float
    estimated: bool  # False: the stated noise is kept (`note` says why)
    n_pairs: int = 0
    n_tracklets: int = 0
    rounds: int = 0
    at_bound: tuple[str, ...] = ()
    note: str = ""
    class_scale: dict[str, float] = field(default_factory=dict, repr=False)  # variance scales s_c
    look_scale: float = 0.0  # s_b: the variance (a scale of the stated) of the error a look shares (looks.py)
    odom_together: bool = False  # the pairs do not separate translation from rotation drift: one scale for both
    clearly_below: tuple[str, ...] = ()  # classes whose scale is below 1 by 1 / MAX_RSE standard errors
    frame_offset: int = 0  # each detection is attached to the pose this many frames from the one it is logged at
    offset_gain: float = 0.0  # the likelihood gain (overlap-corrected) that took it

    def model_scale(self) -> dict[str, float]:
        """The measurement variance scales the model uses: the estimate, never below the stated (1). A scatter
        within passes smaller than stated does not show that the measurements are better than stated: an error
        that a pass shares (the same partial view of an object, frame after frame) is not in it."""
        return {c: max(s, 1.0) for c, s in self.class_scale.items()}

    def merely_overstated(self) -> bool:
        """A class clearly below its stated noise, by `OVERSTATED` at least, in a log whose scatter within passes
        still holds more than `LOOK_ROOM` of the stated variance: there the noise is merely overstated (no room for
        an error a pass shares), and the scatter is the measurements' noise. The map keeps the stated (`model_scale`), but the
        odometry's variance components must be read on a graph that weighs the measurements as they scatter: with
        them weighed at the stated, the solve puts the loops' misclosure on the measurements and the odometry's
        residuals read 0.6-0.9x its drawn noise (paper, hard, aliasing, mu2016 and tiles at m = 0.5)."""
        return (any(self.class_scale.get(c, 1.0) <= OVERSTATED for c in self.clearly_below) and self.look_scale == 0.0
                and (self.meas_sigma / self.stated_meas_sigma) ** 2 > LOOK_ROOM)

    def above_stated(self, tol: float) -> bool:
        """The data shows the log's noise understated (its model overconfident, the side on which decisions go
        wrong): a sigma above the stated by more than `tol` (relative), an error that a pass shares, or a clock error."""
        pairs = ((self.meas_sigma, self.stated_meas_sigma), (self.odom_sigma_xy, self.stated_odom_sigma_xy),
                 (self.odom_sigma_theta, self.stated_odom_sigma_theta))
        return self.estimated and (any(a > (1.0 + tol) * b for a, b in pairs if b > 0)
                                   or self.look_scale > 0.0 or self.frame_offset != 0)

    def floored(self) -> list[str]:
        """The classes whose estimate is below the stated noise (the model keeps the stated)."""
        return [c for c, s in self.class_scale.items() if s < 1.0]

    def as_dict(self) -> dict[str, Any]:
        """For metrics.json and the report."""
        return {"estimated": self.estimated, "note": self.note,
                "stated": {"meas_sigma": self.stated_meas_sigma, "odom_sigma_xy": self.stated_odom_sigma_xy,
                           "odom_sigma_theta": self.stated_odom_sigma_theta},
                "estimate": {"meas_sigma": self.meas_sigma, "odom_sigma_xy": self.odom_sigma_xy,
                             "odom_sigma_theta": self.odom_sigma_theta},
                "meas_sigma_per_class": dict(self.class_meas_sigma), "n_pairs": self.n_pairs,
                "look_sigma": self.look_sigma(), "n_tracklets": self.n_tracklets, "rounds": self.rounds, "at_bound": list(self.at_bound),
                "meas_floored": self.floored(), "frame_offset": self.frame_offset, "summary": self.sentence()}

    def pair_noise(self) -> tuple[dict[str, float], float, float] | None:
        """What the clock-error test scores pairs with (`clock.estimate_frame_offset`); None when not estimated."""
        return (self.class_scale, self.odom_sigma_xy, self.odom_sigma_theta) if self.estimated else None

    def look_sigma(self) -> float:
        """The error a look shares, as a sigma (m) at the median stated covariance; 0 when there is none."""
        return float(np.sqrt(self.look_scale) * self.stated_meas_sigma)

    def sentence(self) -> str:
        """One line for the summary: what was estimated against what the log says."""
        if not self.estimated:
            return f"noise: the stated noise is kept ({self.note})"
        bound = f"; at the bound: {', '.join(self.at_bound)}" if self.at_bound else ""
        if self.floored():
            bound += (f"; below the stated for {', '.join(self.floored())}: the model keeps the stated there (errors a "
                      "pass shares are not in the scatter within it)")
        if self.look_scale > 0.0:
            bound += f"; a pass shares an error of {self.look_sigma():.3g} m (the view it had of the object)"
        if self.frame_offset:
            n = -self.frame_offset
            bound += (f"; the detections are logged {abs(n)} frame{'s' if abs(n) > 1 else ''} "
                      f"{'after' if n > 0 else 'before'} the pose they were seen from: each is attached to that pose")
        return (f"noise: centroids scatter {self.meas_sigma:.3g} m, the log says {self.stated_meas_sigma:.3g} m; odometry "
                f"{self.odom_sigma_xy:.3g} m / {self.odom_sigma_theta:.3g} rad per step, the log says "
                f"{self.stated_odom_sigma_xy:.3g} m / {self.stated_odom_sigma_theta:.3g} rad{bound}")


def stated_noise(p: Problem, note: str = "not estimated") -> NoiseEstimate:
    """The log's own noise, as an estimate that was not made."""
    s = _median_sigma(p)
    return NoiseEstimate(s, s, {}, p.sigma_xy, p.sigma_theta, p.sigma_xy, p.sigma_theta, False, note=note)


def with_noise(p: Problem, est: NoiseEstimate, looks: np.ndarray | None = None, as_scattered: bool = False) -> Problem:
    """The problem with the estimated noise (each measurement's covariance scaled by its class's variance scale;
    the graph's factors with the error a look shares, when there is one: `looks` gives each detection's look).
    `as_scattered`: the scale as estimated for a class whose scatter is between `LOOK_ROOM` (below: read as an error
    a pass shares) and `OVERSTATED` of its stated variance (`NoiseEstimate.merely_overstated`)."""
    scale = p.per_class({c: s if LOOK_ROOM < s <= OVERSTATED else max(s, 1.0) for c, s in est.class_scale.items()}
                        if as_scattered else est.model_scale())
    cov = p.cov * scale[:, None, None]
    if p.planar:
        cov[:, 2, 2] = 1.0
    graph = look_factor_covariances(cov, scale, est.look_scale, looks, p.planar)
    shared = None if graph is None else look_shared_covariances(p.cov, est.look_scale, p.planar)
    if p.track_shared is not None:  # a bearing log: its looks are its tracks, their shared error known (problem.py)
        graph, shared = track_factor_covariances(cov, p.track_shared, p.track_size), p.track_shared
    return replace(shift_frames(p, est.frame_offset), cov=cov, sigma_xy=est.odom_sigma_xy,
                   sigma_theta=est.odom_sigma_theta, _factors={}, last_solution=None, graph_cov=graph, shared_cov=shared)


def fit_noise(p: Problem, poses: np.ndarray, ii: np.ndarray, jj: np.ndarray, bound: float,
              n_tracklets: int = 0, cross: np.ndarray | None = None) -> NoiseEstimate:
    """The variance components from detection pairs (module docstring), the log's noise as the start; with
    `cross` (a pair's two detections are of two looks), the error a look shares too (looks.py)."""
    if len(ii) < MIN_PAIRS:
        return stated_noise(p, f"too little to estimate from: {len(ii)} detection pairs in passes, {MIN_PAIRS} needed")
    d = p.dim
    w, c = p.world(poses)
    ii, jj, a, b = in_time_order(p.frame_index, ii, jj)
    looks = cross is not None and int(np.count_nonzero(cross)) >= MIN_PAIRS
    r = w[jj] - w[ii]
    odo_xy, odo_th = drift_components(poses[:, :d], a, b, w[jj])
    labels = p.label
    counts = np.bincount(np.concatenate([labels[ii], labels[jj]]), minlength=len(p.classes) + 1)
    own = [k for k in range(1, len(p.classes) + 1) if counts[k] >= 2 * MIN_CLASS_PAIRS]
    groups = [[k] for k in own] if len(own) > 1 else []
    rest = [k for k in range(1, len(p.classes) + 1) if [k] not in groups]
    if rest:
        groups.append(rest)
    B = [_class_component(c, labels, ii, jj, g) for g in groups] + [odo_xy, odo_th]
    lo = np.array([1.0 / bound**2] * len(groups) + [(p.sigma_xy / bound) ** 2, (p.sigma_theta / bound) ** 2])
    hi = np.array([bound**2] * len(groups) + [(p.sigma_xy * bound) ** 2, (p.sigma_theta * bound) ** 2])
    theta0 = np.array([1.0] * len(groups) + [p.sigma_xy**2, p.sigma_theta**2])
    if looks:  # the last component: the error a look shares, from 0 (none) up
        B.append(look_component(c, ii, jj, np.asarray(cross)))
        lo, hi, theta0 = np.append(lo, 0.0), np.append(hi, bound**2), np.append(theta0, 0.1)
    theta, F, keep = _fisher_scoring(r, np.stack(B), theta0, lo, hi, d)
    # relative standard error of each sigma: se(v) / (2 v), doubled because the pairs overlap
    rse = np.sqrt(np.maximum(np.diag(np.linalg.pinv(F)), 0.0)) / np.maximum(theta, 1e-300)
    g = len(groups)
    sxy = float(np.sqrt(theta[g])) if rse[g] <= MAX_RSE else p.sigma_xy
    sth = float(np.sqrt(theta[g + 1])) if rse[g + 1] <= MAX_RSE else p.sigma_theta
    together = False
    if max(rse[g], rse[g + 1]) > MAX_RSE:
        # the data cannot separate translation from rotation drift: one scale for both, in the stated ratio
        B1 = np.stack([*B[:g], p.sigma_xy**2 * odo_xy + p.sigma_theta**2 * odo_th, *B[g + 2:]])
        t1, F1, keep1 = _fisher_scoring(r, B1, np.concatenate([theta[:g], [1.0], theta[g + 2:]]),
                                        np.concatenate([lo[:g], [1.0 / bound**2], lo[g + 2:]]),
                                        np.concatenate([hi[:g], [bound**2], hi[g + 2:]]), d)
        rse1 = np.sqrt(max(np.linalg.pinv(F1)[g, g], 0.0)) / max(t1[g], 1e-300)
        if rse1 <= MAX_RSE:
            theta = np.concatenate([t1[:g], [p.sigma_xy**2 * t1[g], p.sigma_theta**2 * t1[g]], t1[g + 1:]])
            keep, together = keep1, True
            sxy, sth = p.sigma_xy * float(np.sqrt(t1[g])), p.sigma_theta * float(np.sqrt(t1[g]))
            rse[g] = rse[g + 1] = rse1
    # the look's shared error, where the data shows one (its estimate 1 / MAX_RSE standard errors from 0)
    look_scale = 0.0
    if looks:
        Fl, m = (F1, g + 1) if together else (F, g + 2)
        look_scale = float(theta[g + 2]) if np.sqrt(max(np.linalg.pinv(Fl)[m, m], 0.0)) <= MAX_RSE * theta[g + 2] else 0.0
    class_scale = {p.classes[k - 1]: float(theta[n]) for n, grp in enumerate(groups) for k in grp}
    below = tuple(p.classes[k - 1] for n, grp in enumerate(groups) for k in grp
                  if 1.0 - theta[n] >= rse[n] * theta[n] / MAX_RSE)
    at = [f"meas_sigma[{', '.join(p.classes[k - 1] for k in grp)}]" for n, grp in enumerate(groups)
          if np.isclose(theta[n], lo[n]) or np.isclose(theta[n], hi[n])]
    at += [n for n, v, i in (("odom_sigma_xy", sxy, g), ("odom_sigma_theta", sth, g + 1))
           if np.isclose(v**2, lo[i]) or np.isclose(v**2, hi[i])]
    scale = p.per_class(class_scale)
    per_class = {}
    if g > 1:  # the classes with a scale of their own
        per_class = {p.classes[grp[0] - 1]: float(np.sqrt(theta[n]) * _median_sigma(p, p.label == grp[0]))
                     for n, grp in enumerate(groups) if len(grp) == 1}
    unsupported = [n for n, i in (("odom_sigma_xy", g), ("odom_sigma_theta", g + 1)) if rse[i] > MAX_RSE]
    note = f"{int(keep.sum())} of {len(r)} pairs"
    if together:
        note += "; odometry translation and rotation scaled together (the data does not separate them)"
    if unsupported:
        note += f"; the data does not determine {', '.join(unsupported)}: stated value kept"
    return NoiseEstimate(_median_sigma(p), _median_sigma(p, scale=scale), per_class, p.sigma_xy, p.sigma_theta,
                         sxy, sth, True, n_pairs=int(keep.sum()), n_tracklets=n_tracklets, at_bound=tuple(at),
                         note=note, class_scale=class_scale, look_scale=look_scale, clearly_below=below, odom_together=together)


def _fisher_scoring(r: np.ndarray, B: np.ndarray, theta: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    d: int, iters: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ML of theta in cov(r_p) = sum_m theta_m B_mp, with pairs beyond the TRIM bound left out (re-decided
    each iteration). Returns theta, the Fisher information F and the pairs kept."""
    bound = chi2.ppf(TRIM, d)
    keep = np.ones(len(r), bool)
    F = np.eye(len(theta))
    Bt = np.ascontiguousarray(np.moveaxis(B, 1, -1))  # (M, d, d, P): the sums below as products of (M, P) rows
    for _ in range(iters):
        Ci = np.linalg.inv(np.tensordot(theta, B, axes=1))
        y = (Ci @ r[:, :, None])[:, :, 0]
        keep = (r * y).sum(axis=1) <= bound
        Bk, Cik, yk = Bt[..., keep], np.moveaxis(Ci[keep], 0, -1), y[keep]
        A = [[sum((Cik[i, j] * Bk[:, j, k] for j in range(1, d)), Cik[i, 0] * Bk[:, 0, k]) for k in range(d)]
             for i in range(d)]  # (Ci B_m)_ik, (M, P) each
        F = 0.5 * sum((A[i][k] @ A[k][i].T for i in range(d) for k in range(d)), np.zeros((len(B), len(B))))  # tr(A_m A_n)
        q = 0.5 * sum((Bk[:, i, j] @ (yk[:, i] * yk[:, j]) for i in range(d) for j in range(d)), np.zeros(len(B)))
        new = np.clip(np.linalg.lstsq(F, q, rcond=None)[0], lo, hi)
        done = np.all(np.abs(new - theta) <= 1e-4 * np.abs(theta))
        theta = new
        if done:
            break
    return theta, F, keep


def _class_component(c: np.ndarray, labels: np.ndarray, ii: np.ndarray, jj: np.ndarray, group: list[int]) -> np.ndarray:
    """d(cov of w_j - w_i) / d(variance scale of the classes in `group`)."""
    gi = np.isin(labels[ii], group)[:, None, None]
    gj = np.isin(labels[jj], group)[:, None, None]
    return np.asarray(c[ii] * gi + c[jj] * gj)


def _median_sigma(p: Problem, mask: np.ndarray | None = None, scale: np.ndarray | None = None) -> float:
    """The median over measurements (`mask`) of sqrt(trace(C) / d), the isotropic sigma a covariance amounts to,
    each C times its variance `scale`."""
    d = p.dim
    sig = np.sqrt(np.trace(p.cov[:, :d, :d], axis1=1, axis2=2) / d) * (1.0 if scale is None else np.sqrt(scale))
    sig = sig if mask is None else sig[mask]
    return float(np.median(sig)) if len(sig) else float("nan")


def estimate_noise(p: Problem, poses: np.ndarray, ev: np.ndarray, alpha: np.ndarray, cfg: OptimizeConfig,
                   log_p0: float, rounds: int = 5) -> tuple[Problem, NoiseEstimate, Tracklets]:
    """Tracklets and the noise estimated from them, iterated until they agree (module docstring): the problem
    with the estimated noise, the estimate, and the tracklets built with a noise within `CONVERGED` of it."""
    def tracklets(q: Problem) -> Tracklets:
        return build_tracklets(q, poses, ev, alpha, cfg.dp_concentration, log_p0, cfg.gate_chi2, cfg.pass_gap,
                               cfg.soft_counts)

    tr = tracklets(p)
    used = stated_noise(p)
    for r in range(1, rounds + 1):
        ii, jj = tracklet_pairs(tr.members)
        est = fit_noise(shift_frames(p, used.frame_offset), poses, ii, jj, cfg.noise.estimate_bound, len(tr))
        if not est.estimated:
            return (p, est, tr) if not used.estimated else (p, est, tracklets(p))
        # the clock error (a tracklet cut short by it, or by a gate too narrow, comes back next round)
        offset, gain = estimate_frame_offset(p, poses, tr.members, est.pair_noise(), cfg.noise.max_frame_offset,
                                             used.frame_offset, MIN_PAIRS, TRIM)
        if offset != used.frame_offset:
            est = fit_noise(shift_frames(p, offset), poses, ii, jj, cfg.noise.estimate_bound, len(tr))
        est = replace(est, rounds=r, frame_offset=offset, offset_gain=gain)
        if (agree(est, used, CONVERGED) and offset == used.frame_offset) or r == rounds:
            break
        used = est
        tr = tracklets(with_noise(p, est))
    return with_noise(p, est), est, tr


def agree(a: NoiseEstimate, b: NoiseEstimate, tol: float = 0.03, above: float | None = None) -> bool:
    """Every sigma of `a` within `tol` of b's (relative), and at most `above` over it where that is given (b was
    then the overconfident one)."""
    up = tol if above is None else above
    pairs = [(a.odom_sigma_xy, b.odom_sigma_xy), (a.odom_sigma_theta, b.odom_sigma_theta)]
    sa, sb = a.model_scale(), b.model_scale()
    pairs += [(np.sqrt(sa.get(k, 1.0)), np.sqrt(sb.get(k, 1.0))) for k in set(sa) | set(sb)]
    pairs += [(np.sqrt(a.look_scale), np.sqrt(b.look_scale))]
    return all(-tol * (s := max(abs(y), 1e-300)) <= x - y <= up * s for x, y in pairs)


def estimate_with_closures(p: Problem, poses: np.ndarray, tr: Tracklets, assign: np.ndarray,
                           cfg: OptimizeConfig, offset: int = 0, gain: float = 0.0) -> NoiseEstimate:
    """The estimate again with the loop closures of an association too: the last detection of each pass of an
    object paired with the first of its next pass, under dead reckoning (`poses`), adds the drift over every
    loop, which is what determines the odometry's noise (within a pass it is small beside the measurements').
    With `optimize.noise.look_error`, the error a pass shares is fitted too, from each pass paired with the next
    two (looks.py), in a log whose scatter within passes holds at most a fifth of the stated variance
    (`LOOK_ROOM`), for the classes below their stated noise by 1 / MAX_RSE standard errors of the estimate: there the
    stated noise is not in the scatter, and what is missing is what a pass shares. A class whose scatter is its
    stated noise shows no room for one (and a wrong loop closure must not pass for one). The model with it is
    taken where the data shows such an error; otherwise the estimate without it stands. `offset`: the frame offset
    estimated with the tracklets (`estimate_frame_offset`), kept."""
    p = shift_frames(p, offset)
    est = _with_closures(p, poses, tr, assign, cfg)
    return replace(est, frame_offset=offset, offset_gain=gain) if est.estimated else est


def _with_closures(p: Problem, poses: np.ndarray, tr: Tracklets, assign: np.ndarray, cfg: OptimizeConfig) -> NoiseEstimate:
    """`estimate_with_closures` on a problem whose detections are on their poses."""
    ii, jj = tracklet_pairs(tr.members)
    ci, cj = closure_pairs(assign, tr.of, p.frame_index, later=1)
    plain = fit_noise(p, poses, np.concatenate([ii, ci]), np.concatenate([jj, cj]), cfg.noise.estimate_bound, len(tr))
    below = [p.classes.index(c) + 1 for c in plain.clearly_below]
    room = (plain.meas_sigma / plain.stated_meas_sigma) ** 2 <= LOOK_ROOM
    if not cfg.noise.look_error or not plain.estimated or not below or not room:
        return plain
    ci, cj = closure_pairs(assign, tr.of, p.frame_index, later=2)
    cross = np.concatenate([np.zeros(len(ii), bool), np.isin(p.label[ci], below) & np.isin(p.label[cj], below)])
    shared = fit_noise(p, poses, np.concatenate([ii, ci]), np.concatenate([jj, cj]), cfg.noise.estimate_bound,
                       len(tr), cross)
    return shared if shared.look_scale > 0.0 else plain

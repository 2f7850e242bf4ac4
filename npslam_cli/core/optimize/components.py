"""The odometry's noise from the solved graph: variance components (Foerstner 1979; iterated, it is REML).

Detection pairs (noise.py) see the odometry only through the drift between two detections of one object, each
pair on its own, so over a long log the per-step drift is loosely determined (a relative error of 20-30 % on
the paper's scene). The solved graph sees it through every loop the association closes and every set of objects
seen together at once. After a solve, each group g of rows of the whitened system (the odometry factors'
translation rows, their rotation rows) has residuals e_g and a redundancy r_g = sum over its rows of 1 - h_jj,
h = J (J^T J)^-1 J^T the hat matrix of the whitened Jacobian J: the share of the rows' freedom the solve did
not spend. E[e_g^T e_g] = r_g when the noise the graph was built with is right, so

    sigma_g^2 <- sigma_g^2 * e_g^T e_g / r_g

is the estimate, with a relative standard error of about sqrt(1 / (2 r_g)) on the sigma. Factors beyond the
chi-square 0.999 bound (a wrong association) are left out of both sums.

The hat matrix needs the blocks of the covariance (J^T J)^-1 that the factors touch. Poses form a chain
(odometry joins consecutive poses only; a measurement joins a pose and an object), so with the objects
eliminated last the pose block is block-tridiagonal: its inverse's diagonal and first off-diagonal blocks come
from one forward and one backward sweep, and the objects enter through their Schur complement. The cost is
linear in the poses times the objects' dimension; a graph where that is too large keeps the pairs' estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from npslam_cli.core.graph import PoseGraph
from npslam_cli.core.optimize.noise import NoiseEstimate
from npslam_cli.core.optimize.scores import chi2

TRIM = 0.999  # factors beyond this chi-square bound (per their rows) are left out of the sums
MAX_DENSE = 3e7  # poses x pose dim x objects x object dim above this: too large for the dense object columns
GRAPH_NOTE = "; odometry from the solved graph's residuals"
MIN_REDUNDANCY = 10.0  # a group with less redundancy than this says nothing (its sigma's rse would be > 0.22)


@dataclass(frozen=True)
class Components:
    """Per group of rows: the sum of squared whitened residuals, the redundancy, the rows counted."""

    sums: dict[str, float]
    redundancy: dict[str, float]
    rows: dict[str, int]
    left_out: int  # factors beyond the TRIM bound

    def factor(self, group: str) -> float | None:
        """e^T e / r of the group: the factor its variance is off by (None: too little redundancy)."""
        r = self.redundancy.get(group, 0.0)
        return self.sums[group] / r if r >= MIN_REDUNDANCY else None


def odometry_rows(planar: bool) -> list[str]:
    """The group of each row of an odometry factor: gtsam's Pose2 is (x, y, theta), Pose3 (rotation, translation)."""
    return ["xy", "xy", "theta"] if planar else ["theta"] * 3 + ["xy"] * 3


def variance_components(g: PoseGraph) -> Components | None:
    """The odometry's variance components of the solved graph `g` (module docstring); None when the graph is not a
    chain of poses or too large for the dense object columns."""
    q, d = (3, 2) if g.planar else (6, 3)
    n, objs = len(g.pose_ids), {k: i for i, k in enumerate(g.object_ids)}
    if g.pose_ids != list(range(n)) or n * q * len(objs) * d > MAX_DENSE:
        return None
    factors = g.whitened_factors()
    m = len(objs) * d
    Hd = np.zeros((n, q, q))  # pose diagonal blocks
    Ho = np.zeros((max(n - 1, 0), q, q))  # (t, t+1) blocks
    Hpo = np.zeros((n, len(objs), q, d))  # pose-object blocks
    Hll = np.zeros((len(objs), d, d))  # block-diagonal: a factor touches one object
    odo_t, odo_A, odo_b = [], [], []
    meas_t, meas_k, meas_A = [], [], []
    for kind, keys, A, b in factors:
        names = [k for k, _ in keys]
        if kind == "odometry" and names == ["x", "x"] and keys[1][1] == keys[0][1] + 1:
            odo_t.append(keys[0][1])
            odo_A.append(A)
            odo_b.append(b)
        elif kind == "measurement" and names == ["x", "l"]:
            meas_t.append(keys[0][1])
            meas_k.append(objs[keys[1][1]])
            meas_A.append(A)
        elif names == ["x"]:
            Hd[keys[0][1]] += A.T @ A
        elif names == ["l"]:
            Hll[objs[keys[0][1]]] += A.T @ A
        else:
            return None  # not a chain of poses with objects seen from them
    ot = np.array(odo_t, dtype=np.int64)
    if len(ot):
        OA = np.stack(odo_A)
        Oa, Ob = OA[:, :, :q], OA[:, :, q:]
        np.add.at(Hd, ot, np.einsum("fri,frj->fij", Oa, Oa))
        np.add.at(Hd, ot + 1, np.einsum("fri,frj->fij", Ob, Ob))
        np.add.at(Ho, ot, np.einsum("fri,frj->fij", Oa, Ob))
    if meas_t:
        mt, mk, MA = np.array(meas_t), np.array(meas_k), np.stack(meas_A)
        Mp, Ml = MA[:, :, :q], MA[:, :, q:]
        np.add.at(Hd, mt, np.einsum("fri,frj->fij", Mp, Mp))
        np.add.at(Hpo, (mt, mk), np.einsum("fri,frj->fij", Mp, Ml))
        np.add.at(Hll, mk, np.einsum("fri,frj->fij", Ml, Ml))
    Hpl = np.ascontiguousarray(Hpo.transpose(0, 2, 1, 3)).reshape(n, q, m)
    try:
        G, Goff, U = _tridiagonal_inverse(Hd, Ho, Hpl)
        S = np.zeros((m, m))
        for k in range(len(objs)):
            S[k * d:(k + 1) * d, k * d:(k + 1) * d] = Hll[k]
        S_ll = np.linalg.inv(S - Hpl.reshape(n * q, m).T @ U.reshape(n * q, m)) if m else np.zeros((0, 0))
    except np.linalg.LinAlgError:
        return None
    if not len(ot):
        return Components({"xy": 0.0, "theta": 0.0}, {"xy": 0.0, "theta": 0.0}, {"xy": 0, "theta": 0}, 0)
    W = U @ S_ll  # (n, q, m): minus the pose-object covariance
    cov_tt = G + np.einsum("tim,tjm->tij", W, U)
    cov_next = Goff + np.einsum("tim,tjm->tij", W[:-1], U[1:])
    C = np.concatenate([np.concatenate([cov_tt[ot], cov_next[ot]], axis=2),
                        np.concatenate([np.swapaxes(cov_next[ot], 1, 2), cov_tt[ot + 1]], axis=2)], axis=1)
    Ob_ = np.stack(odo_b)
    hat = np.einsum("fri,fij,frj->fr", OA, C, OA)
    keep = (Ob_**2).sum(axis=1) <= chi2.ppf(TRIM, Ob_.shape[1])
    groups = np.array(odometry_rows(g.planar))
    sums, red, rows = {}, {}, {}
    for grp in ("xy", "theta"):
        cols = groups == grp
        sums[grp] = float((Ob_[keep][:, cols] ** 2).sum())
        red[grp] = float((1.0 - hat[keep][:, cols]).sum())
        rows[grp] = int(keep.sum() * cols.sum())
    return Components(sums, red, rows, int((~keep).sum()))


def _tridiagonal_inverse(Hd: np.ndarray, Ho: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the symmetric block-tridiagonal H (diagonal blocks Hd, blocks (t, t+1) Ho): the diagonal and first
    off-diagonal blocks of H^-1, and H^-1 R for the block rows R (n, q, m), by one forward and one backward sweep
    (H = L D L^T with L's blocks Ho^T D^-1)."""
    n, q, _ = Hd.shape
    inv, HoT = np.linalg.inv, np.swapaxes(Ho, 1, 2)
    Dinv, Y, X = np.empty_like(Hd), np.empty_like(R), np.empty_like(Ho)  # X[t - 1] = Ho[t - 1]^T Dinv[t - 1]
    d = Dinv[0] = inv(Hd[0])
    y = Y[0] = R[0]
    for t in range(1, n):
        x = X[t - 1] = HoT[t - 1] @ d
        d = Dinv[t] = inv(Hd[t] - x @ Ho[t - 1])
        y = Y[t] = R[t] - x @ y
    G, Goff, U = np.empty_like(Hd), np.empty((max(n - 1, 0), q, q)), np.empty_like(R)
    XT = np.swapaxes(X, 1, 2)  # Dinv[t] Ho[t]
    g = G[-1] = Dinv[-1]
    u = U[-1] = Dinv[-1] @ Y[-1]
    for t in range(n - 2, -1, -1):
        o = Goff[t] = -XT[t] @ g
        g = G[t] = Dinv[t] - o @ X[t]
        u = U[t] = Dinv[t] @ Y[t] - XT[t] @ u
    return G, Goff, U


Steps = dict[str, tuple[float, float]]  # per group: the sigma a graph was solved with, and its one step from there


def secant(used: float, step: float, before: tuple[float, float] | None) -> float:
    """The fixed point of the step s -> s sqrt(e^T e / r), from this round (`used` -> `step`) and the last
    (`before`): the secant of log(step / used) against log(used), where it is zero. The plain step converges
    linearly (on the aliasing preset three rounds left sigma_xy at 1.16x its fixed point, 1.28x the drawn); the
    secant's move is kept within 2x of the plain step's, else the plain step is taken."""
    if before is None:
        return step
    (u0, s0), x1, h1 = before, np.log(used), np.log(step / used)
    x0, h0 = np.log(u0), np.log(s0 / u0)
    if abs(x1 - x0) < 1e-9 or abs(h1 - h0) < 1e-9:
        return step
    v = float(np.exp(x1 - h1 * (x1 - x0) / (h1 - h0)))
    return v if 0.5 <= v / step <= 2.0 else step


def refine_odometry(est: NoiseEstimate, g: PoseGraph, sigma_xy: float, sigma_theta: float, bound: float,
                    before: Steps | None = None) -> tuple[NoiseEstimate, Steps]:
    """`est` with its odometry sigmas taken from the variance components of `g`, a graph solved with the odometry
    noise (`sigma_xy`, `sigma_theta`): one step of the estimate (module docstring) from there, or with the last
    round's step (`before`), the secant to their fixed point (`secant`). A group with too little redundancy, or a
    graph that is not a chain, keeps the estimate it had, and the note says so. Returns it and this round's steps."""
    c = variance_components(g)
    steps: Steps = {}
    if c is None:
        return replace(est, note=est.note + "; odometry from detection pairs (the graph is not a chain of poses or "
                                            "too large for its variance components)"), steps
    new = {"xy": est.odom_sigma_xy, "theta": est.odom_sigma_theta}
    at = [a for a in est.at_bound if not a.startswith("odom_")]
    kept = []
    groups: list[tuple[str, float, float]] = [("xy", sigma_xy, est.stated_odom_sigma_xy),
                                              ("theta", sigma_theta, est.stated_odom_sigma_theta)]
    fit = c
    together = est.odom_together or (c.factor("xy") is None and c.factor("theta") is None)
    if together:  # as the pairs found them, or neither with enough redundancy alone: one scale for both, pooled
        fit = replace(c, sums={"xy": c.sums["xy"] + c.sums["theta"]},
                      redundancy={"xy": c.redundancy["xy"] + c.redundancy["theta"]})
        groups = groups[:1]
    for grp, used, stated in groups:
        f = fit.factor(grp)
        if f is None:
            kept += [grp] if not together else ["xy", "theta"]
            at += [a for a in est.at_bound if a == f"odom_sigma_{grp}" or together and a.startswith("odom_")]
            continue
        steps[grp] = (used, used * np.sqrt(f))
        v = float(np.clip(secant(used, used * np.sqrt(f), (before or {}).get(grp)), stated / bound, stated * bound))
        if np.isclose(v, stated / bound) or np.isclose(v, stated * bound):
            at.append(f"odom_sigma_{grp}")
        new[grp] = v
        if together:  # (the rotation in the ratio the graph was solved with, within its own bound)
            st = est.stated_odom_sigma_theta
            new["theta"] = float(np.clip(v * sigma_theta / sigma_xy, st / bound, st * bound))
            if np.isclose(new["theta"], st / bound) or np.isclose(new["theta"], st * bound):
                at.append("odom_sigma_theta")
    base = est.note.split(GRAPH_NOTE)[0]  # (the last round's words replaced, not repeated)
    note = (f"{base}{GRAPH_NOTE} (redundancy {c.redundancy['xy']:.0f} of "
            f"{c.rows['xy']} translation rows, {c.redundancy['theta']:.0f} of {c.rows['theta']} rotation rows"
            + (f", {c.left_out} odometry factors beyond chi-square {TRIM} left out" if c.left_out else "")
            + ("; one scale for both: " + ("the pairs do not separate them" if est.odom_together else
                                            "neither has the redundancy alone") if together else "") + ")")
    if kept:
        had = "the detection pairs'" if before is None else "the last graph round's"
        note += f"; too little redundancy for odom_sigma_{', odom_sigma_'.join(kept)}: {had} estimate is kept"
    return replace(est, odom_sigma_xy=new["xy"], odom_sigma_theta=new["theta"], at_bound=tuple(at), note=note), steps

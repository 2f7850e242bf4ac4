"""Candidates for the loop-closure test: a tracklet's view of the map and the joint covariance of
its pairings, from the incrementally solved graph.

Each ready tracklet is summarised by its information-weighted world mean under the current
estimate, pinned to the pose of its latest detection (its reference pose). Its candidates are
the objects of a compatible class (Dirichlet evidence ratio above `class_gate`) that never
share a frame with it and lie within a search gate. For objects in the graph the gate and the
test use the *relative* covariance of the pairing, r = l_j - (R_ref o + t_ref):

    Cov(r_a, r_b) = P(l_a, l_b) - P(l_a, x_b) J_b^T - J_a P(x_a, l_b) + J_a P(x_a, x_b) J_b^T

from one joint marginal over every reference pose and candidate object of the group (ISAM2's
Bayes tree), so shared drift is counted once. That joint marginal costs what the Bayes tree's depth costs per object asked
for, so the candidates are first cut with an upper bound on each pairing's relative covariance, and the
tightest is held from the last group the object was in (`held_bound`): the exact joint marginal of the object
and that group's reference pose, carried to the look's pose by the odometry between them. Data added since
only shrinks a marginal, so the bound cuts only pairings the exact gate would refuse. Objects left out of the graph (likely false
positives, or seen too little) are not in the map: they are matched with their own noise only
(no drift, no cross terms), so they never close a loop.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import csr_matrix

from npslam_cli.core.class_model import class_posterior
from npslam_cli.core.optimize.closures import Pending
from npslam_cli.core.optimize.negative import log_missed
from npslam_cli.core.optimize.scores import class_join, class_new, crp_join, crp_new
from npslam_cli.core.optimize.state import Look

if TYPE_CHECKING:
    from npslam_cli.core.optimize.state import ReplayState

# Objects are prefiltered on where they were when last read (`_Replay.positions`): this much (m) is
# allowed for the map's corrections since then; the test itself uses their position now.
MARGIN = 1.0
# `held_bound`'s allowance for what its linearized model leaves out (relinearization since the marginal was taken,
# the drift's lever arms taken on the dead-reckoned poses); the pairings it cuts are far outside the gate
HELD_SAFETY = 1.5


def jacobian(planar: bool, R: np.ndarray, o: np.ndarray) -> np.ndarray:
    """d(R o + t)/d(pose tangent) in gtsam's order (Pose2: x y theta; Pose3: rotation, translation)."""
    if planar:
        return np.column_stack([R[:2, :2], R[:2, :2] @ np.array([-o[1], o[0]])])
    sk = np.array([[0.0, -o[2], o[1]], [o[2], 0.0, -o[0]], [-o[1], o[0], 0.0]])
    return np.hstack([-R @ sk, R])


def jacobians(planar: bool, R: np.ndarray, o: np.ndarray) -> np.ndarray:
    """`jacobian` for stacks R (m, d, d) and o (m, d)."""
    if planar:
        return np.concatenate([R, (R @ np.stack([-o[:, 1], o[:, 0]], axis=1)[:, :, None])], axis=2)
    sk = np.zeros((len(o), 3, 3))
    sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = -o[:, 2], o[:, 1], -o[:, 0]
    sk = sk - np.transpose(sk, (0, 2, 1))
    return np.concatenate([-R @ sk, R], axis=2)


def held_bound(rp: ReplayState, ids: np.ndarray, rf: int, wm: np.ndarray, o2: float) -> np.ndarray:
    """Upper bounds on the largest eigenvalue of Cov(l_k - w) for the objects `ids` and a point w (world mean
    wm, at distance sqrt(o2) from pose rf), from the joint marginal of l_k and the reference pose c of the last
    group l_k was a candidate in (inf where it was in none). With w_c the point w rigidly attached to pose c,
    l_k - w = (l_k - w_c) + (w_c - w), and standard deviations add (Minkowski):

        lambda_max Cov(l_k - w) <= (sqrt(lambda_max A P(c, l_k) A^T) + sqrt(V(c, rf)))^2,   A = [-J_c(w), I],

    J_c(w) the Jacobian of w_c in pose c. The first term is the marginal of that group's graph, which today's
    graph only adds information to; V bounds the relative pose of c and rf by the odometry between them alone
    (`Drift.point_variance`). Both are bounds in the linearized model; HELD_SAFETY allows for the rest."""
    ix, d = rp.ix, rp.d
    out = np.full(len(ids), np.inf)
    rc = ix.rel_rf[ids]
    has = rc >= 0
    if not has.any():
        return out
    rc = rc[has]
    T = rp.pose_matrices(rc)
    R, tc = T[:, :d, :d], T[:, :d, 3]
    o = np.einsum("nji,nj->ni", R, wm[None, :] - tc)  # w in each pose c's frame
    A = np.concatenate([-jacobians(rp.p.planar, R, o), np.broadcast_to(np.eye(d), (len(rc), d, d))], axis=2)
    C = A @ ix.rel_P[ids[has]] @ np.transpose(A, (0, 2, 1))
    lam = np.maximum(np.linalg.eigvalsh(C)[:, -1], 0.0)
    out[has] = HELD_SAFETY * (np.sqrt(lam) + np.sqrt(rp.drift.point_variance(rc, rf, o2))) ** 2
    return out


def look(rp: ReplayState, t: int, upto: int) -> Look:
    """Tracklet t's known members against the map: summary and prefiltered candidates."""
    d, cfg = rp.d, rp.cfg
    dets = rp.tr.members[t][:upto]
    w, c = rp.world(dets)
    ci = np.linalg.inv(c)
    Cm = np.linalg.inv(ci.sum(axis=0))
    wm = Cm @ np.einsum("nij,nj->i", ci, w)
    shared = rp.shared(dets)
    if shared is not None:  # the error the look shares does not average out over its detections (looks.py)
        Cm = Cm + shared
    e = rp.ev[dets].sum(axis=0)
    rf = int(rp.p.frame_index[dets[-1]])
    frames = frozenset(rp.p.frame_index[dets].tolist())
    Tr = rp.pose_matrices(np.array([rf]))[0]
    o = Tr[:3, :3].T @ (np.append(wm, 0.0) if d == 2 else wm) - Tr[:3, :3].T @ Tr[:3, 3]
    Jx = jacobian(rp.p.planar, Tr[:3, :3], o)
    cn = class_new(rp.alpha, e)
    post0 = class_posterior(rp.alpha, e)[0][0]
    false_alone = bool(post0 > cfg.tau)
    pruned = False
    cand: list[int] = []
    prior: list[float] = []
    ix, K = rp.ix, len(rp.objects)
    ids = np.flatnonzero(ix.alive[:K])
    if len(ids):
        # class gate and search gate for every object at once (numpy), then the exact test on the few left
        cj_all = class_join(rp.alpha, ix.counts[ids], e)
        ok = cj_all - cn > np.log(cfg.class_gate)
        ids, cj_all = ids[ok], cj_all[ok]
    if len(ids):
        px = float(np.linalg.eigvalsh(rp.g.marginal("x", rf))[-1])
        lever = 1.0 + float(o @ o)
        # Two cheap upper bounds on the relative covariance: Var(a - b) <= 2 Var(a) + 2 Var(b) from the
        # absolute marginals, and the odometry drift since the object was last seen (more data only shrinks it)
        solved = ix.solved[ids]
        drift = np.asarray(rp.drift.variance(ix.last[ids], rf)) + ix.local_var[ids]
        bound = np.where(solved, np.minimum(drift, 2.0 * (lever * px + ix.bound[ids])), ix.local_var[ids])
        extra = float(np.trace(Cm)) + cfg.local_sigma**2
        bound = bound + extra
        # the held bound only for a look that may close a loop (a likely false positive is tested on local noise)
        held = bound if false_alone else np.where(solved, np.minimum(bound, held_bound(rp, ids, rf, wm, float(o @ o))
                                                                     + extra), bound)
        r2 = ((rp.positions()[ids] - wm) ** 2).sum(axis=1)
        reach = np.sqrt(rp.thresh * bound) + MARGIN
        near = r2 <= reach**2
        for k, cjk, bk, hk in zip(ids[near].tolist(), cj_all[near].tolist(), bound[near].tolist(), held[near].tolist(),
                                  strict=True):
            ob = rp.objects[k]
            if ob.frames & frames:
                continue
            r = rp.position(k) - wm
            q = float(r @ r)
            if q <= rp.thresh * hk:
                cand.append(k)
                prior.append(float(crp_join(np.array([ob.n_tracklets]))[0] + cjk))
            elif q <= rp.thresh * bk:
                pruned = True  # a candidate before the held bound: the look is decided with the group as before
    new = crp_new(cfg.dp_concentration) + rp.log_p0 + cn
    miss0 = 0.0
    if rp.negative:
        # negative evidence (a) at the current estimate: a new real object where earlier frames saw the place and
        # detected nothing there was missed in each of them (`negative`)
        n = int(rp.view().misses(wm[None, :2], np.arange(max(min(frames) - cfg.pass_gap, 0)))[0])
        miss0 = float(log_missed(post0, n, rp.p.p_detect)) if n else 0.0  # type: ignore[arg-type]
    return Look(t, upto, wm, Cm, rf, Jx, frames, new + miss0, cand, np.array(prior), false_alone, miss0,
                pruned)


def hold(rp: ReplayState, looks: list[Look], pairs: list[tuple[int, int]], P: np.ndarray, col_x: dict[int, int],
         col_l: dict[int, int]) -> None:
    """Keep each solved candidate's joint marginal with its latest reference pose of the group (`held_bound`)."""
    d, dp = rp.d, 3 if rp.p.planar else 6
    latest: dict[int, int] = {}
    for n, c in pairs:
        k = looks[n].cand[c]
        if k in col_l:
            latest[k] = max(latest.get(k, -1), looks[n].rf)
    for k, f in latest.items():
        idx = np.r_[col_x[f]:col_x[f] + dp, col_l[k]:col_l[k] + d]
        rp.ix.rel_P[k] = P[np.ix_(idx, idx)]
        rp.ix.rel_rf[k] = f


def group(rp: ReplayState, looks: list[Look], thresh: float | None = None,
          local_only: bool = False) -> tuple[list[Pending], np.ndarray]:
    """The looks as pending decisions with the joint covariance G of all their pairings, each pairing
    gated at `thresh` (default: the search gate) on its relative covariance; with `local_only` the
    drift is left out (G = 0): the pairing must fit the map as it is, it may not close a loop."""
    thresh = rp.thresh if thresh is None else thresh
    d = rp.d
    pairs = [(n, c) for n, lk in enumerate(looks) for c in range(len(lk.cand))]
    in_graph = sorted({looks[n].cand[c] for n, c in pairs if rp.solved(looks[n].cand[c])})
    refs = sorted({lk.rf for lk in looks if any(rp.solved(k) for k in lk.cand)})
    dp = 3 if rp.p.planar else 6
    col_x = {f: n * dp for n, f in enumerate(refs)}
    col_l = {k: len(refs) * dp + n * d for n, k in enumerate(in_graph)}
    D = len(refs) * dp + len(in_graph) * d
    A = np.zeros((len(pairs) * d, D))
    loose = np.zeros((len(pairs) * d, len(pairs) * d))
    for b, (n, c) in enumerate(pairs):
        lk, k = looks[n], looks[n].cand[c]
        blk = slice(b * d, (b + 1) * d)
        if rp.solved(k):
            A[blk, col_l[k]:col_l[k] + d] = np.eye(d)
            A[blk, col_x[lk.rf]:col_x[lk.rf] + dp] = -lk.Jx
        else:
            loose[blk, blk] = rp.local_variance(k) * np.eye(d)
    if local_only:
        G = loose.copy()
        for b, (n, c) in enumerate(pairs):  # the objects' own noise only: no drift, no cross terms
            k = looks[n].cand[c]
            if rp.solved(k):
                G[b * d:(b + 1) * d, b * d:(b + 1) * d] = rp.local_variance(k) * np.eye(d)
    else:
        P = rp.g.joint_covariance(refs, in_graph) if D else np.zeros((0, 0))
        hold(rp, looks, pairs, P, col_x, col_l)
        As = csr_matrix(A)  # each row touches one object and one pose: A P A^T in O(nnz(A) D), not O(rows D^2)
        G = np.asarray(As @ (As @ P).T) + loose
        G = 0.5 * (G + G.T)
    local = rp.cfg.local_sigma**2 * np.eye(d)
    pend = []
    for n, lk in enumerate(looks):
        keep_c: list[int] = []
        rows: list[int] = []
        rs: list[np.ndarray] = []
        Ss: list[np.ndarray] = []
        for b, (m, c) in enumerate(pairs):
            if m != n:
                continue
            k = lk.cand[c]
            r = rp.position(k) - lk.wm
            S = lk.Cm + local
            tot = G[b * d:(b + 1) * d, b * d:(b + 1) * d] + S
            if float(r @ np.linalg.solve(tot, r)) <= thresh:
                keep_c.append(c)
                rows.append(b)
                rs.append(r)
                Ss.append(S)
        pend.append(Pending(lk.new_score, [lk.cand[c] for c in keep_c], lk.prior[keep_c] if keep_c else np.zeros(0),
                            np.array(rs).reshape(-1, d), np.array(Ss).reshape(-1, d, d), np.array(rows, dtype=np.int64),
                            lk.frames, lk.miss0))
    return pend, G

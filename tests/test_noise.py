"""Noise that is not what the log says: simulations that lie about it, np-graph's estimate of it
(core/optimize/noise.py), decisions undone after the solve (verify.py), and the oracle's better basin."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.optimize import optimize, prepare
from npslam_cli.core.optimize.clock import estimate_frame_offset
from npslam_cli.core.optimize.noise import (
    closure_pairs,
    estimate_noise,
    estimate_with_closures,
    fit_noise,
    tracklet_pairs,
    with_noise,
)
from npslam_cli.core.optimize.problem import Solution, base_log_density, solve
from npslam_cli.core.optimize.verify import undo_inconsistent
from npslam_cli.io.artifacts import MapResult
from npslam_cli.reporting.metrics import evaluate
from npslam_cli.sources.simulate import simulate


@cache
def _log(**kw):
    return simulate(SimulateConfig(**kw))


def _estimate(log, cfg: OptimizeConfig | None = None):
    cfg = cfg or OptimizeConfig()
    p = prepare(log, cfg)
    poses = p.odometry.copy()
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    w, _ = p.world(poses)
    return p, *estimate_noise(p, poses, ev, alpha, cfg, base_log_density(w, cfg.base_margin))


# -- simulations that lie -----------------------------------------------------------------------------------


def test_simulation_states_the_noise_and_draws_a_multiple():
    """meas_noise_scale / odom_noise_scale draw at that multiple while dataset.json states the sigmas; the
    detections of an offset log sit at the frame after their pose (every detection kept but the last frame's)."""
    honest, lying = _log(seed=3), _log(seed=3, meas_noise_scale=2.0, odom_noise_scale=1.5)
    assert lying.dataset["noise"] == honest.dataset["noise"]
    assert lying.dataset["drawn_noise"] == pytest.approx({"meas_sigma": 0.2, "odom_sigma_xy": 0.03, "odom_sigma_theta": 0.015})
    gt = honest.gt_poses[["x", "y"]].to_numpy()
    drift = [np.linalg.norm(log.odometry[["x", "y"]].to_numpy()[-1] - gt[-1]) for log in (honest, lying)]
    assert drift[0] != drift[1]
    off = _log(seed=3, detection_offset=1)
    last = int(honest.odometry["frame"].max())
    kept = honest.measurements[honest.measurements["frame"] < last]
    assert len(off.measurements) == len(kept)
    np.testing.assert_array_equal(off.measurements["frame"].to_numpy(), kept["frame"].to_numpy() + 1)
    np.testing.assert_array_equal(off.measurements["x"].to_numpy(), kept["x"].to_numpy())


def test_mu2016_scale_is_of_the_whole_noise(shared_data):
    """The authors' file holds a noise draw already: a scale makes the total noise that multiple of the stated."""
    log = _log(preset="mu2016", seed=0, meas_noise_scale=1.5)
    assert log.dataset["drawn_noise"]["meas_sigma"] == pytest.approx(1.5 * log.dataset["noise"]["meas_sigma"])


# -- the estimate ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("scale", "odom"), [(1.0, 1.0), (2.0, 1.0), (1.0, 2.0)])
def test_estimate_finds_the_drawn_noise(scale, odom):
    """From tracklets alone (iterated with them), the paper preset's measurement and odometry noise within 25 %
    of what was drawn, whatever the log states."""
    log = _log(seed=0, meas_noise_scale=scale, odom_noise_scale=odom)
    _, _, est, _ = _estimate(log)
    drawn = log.dataset["drawn_noise"]
    assert est.estimated
    assert est.meas_sigma == pytest.approx(drawn["meas_sigma"], rel=0.1)
    assert est.odom_sigma_theta == pytest.approx(drawn["odom_sigma_theta"], rel=0.25)
    assert est.odom_sigma_xy == pytest.approx(drawn["odom_sigma_xy"], rel=0.25)
    assert f"the log says {log.dataset['noise']['meas_sigma']:.3g} m" in est.sentence()


def test_with_noise_scales_each_class():
    """The estimated problem carries each class's variance scale on its measurements and the odometry sigmas."""
    log = _log(seed=0, meas_noise_scale=2.0)
    p, q, est, _ = _estimate(log)
    assert q.sigma_theta == est.odom_sigma_theta and p.sigma_theta == 0.01
    for c, s in est.class_scale.items():
        rows = p.label == p.classes.index(c) + 1
        np.testing.assert_allclose(q.cov[rows, :2, :2], p.cov[rows, :2, :2] * max(s, 1.0))
        assert s > 2.0  # drawn at 2x the stated sigma: 4x the variance
    np.testing.assert_array_equal(q.cov[:, 2, 2], 1.0)


def test_a_scatter_below_the_stated_is_reported_not_trusted():
    """Measurements half as noisy as stated: the estimate says so, the model keeps the stated covariance."""
    log = _log(seed=0, meas_noise_scale=0.5)
    p, q, est, _ = _estimate(log)
    assert est.meas_sigma == pytest.approx(0.05, rel=0.15)
    assert set(est.floored()) == set(p.classes)
    np.testing.assert_allclose(q.cov, p.cov)
    assert "the model keeps the stated" in est.sentence()


@pytest.mark.parametrize(("kw", "expected"), [
    ({"seed": 0, "detection_offset": 1}, -1),
    ({"seed": 1, "detection_offset": 2, "meas_noise_scale": 1.5, "odom_noise_scale": 1.5}, -2),
    ({"seed": 0}, 0),
    ({"preset": "hard", "seed": 0, "meas_noise_scale": 2.0, "odom_noise_scale": 2.0}, 0),
    ({"preset": "aliasing", "seed": 0, "detection_offset": 1}, -1),
])
def test_a_clock_error_between_detections_and_poses_is_found(kw, expected):
    """Detections logged N frames after the pose they were seen from: the tracklets' pairs fit best with each one
    attached N frames earlier, and np-graph's estimate says so; a log without one keeps its frames (hard at twice
    the stated noise: the best shift's raw gain, 10 nats at +1, is the pairs' overlap counted several times over)."""
    p, _, est, tr = _estimate(_log(**kw))
    assert est.frame_offset == expected
    off, gain = estimate_frame_offset(p, p.odometry, tr.members, est.pair_noise(), 3)
    assert off == expected and (gain >= 10.8 if expected else gain < 10.8)
    assert estimate_frame_offset(p, p.odometry, tr.members, est.pair_noise(), 0) == (0, 0.0)
    if expected:  # the noise then is the drawn, not the clock error read as odometry noise
        drawn = _log(**kw).dataset["drawn_noise"]
        assert est.odom_sigma_theta == pytest.approx(drawn["odom_sigma_theta"], rel=0.25)
        assert "logged" in est.sentence() and est.as_dict()["frame_offset"] == expected


def test_np_graph_on_a_late_detector_beats_the_oracle_that_trusts_the_frames():
    """The paper's scene, every detection logged one frame late: np-graph attaches each to the pose it was seen from
    and ends below the oracle, which has the true association but the log's frames."""
    log = _log(seed=0, detection_offset=1)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    ora = optimize(log, log.odometry, OptimizeConfig(method="oracle"))
    e, eo = evaluate(res, log), evaluate(ora, log)
    assert res.noise["frame_offset"] == -1 and e["n_objects"] == 15 and e["matched"] == 15
    assert e["ate_rmse"] < 0.8 * eo["ate_rmse"]


def test_too_short_a_log_keeps_the_stated_noise():
    """No tracklet of 3 detections: the stated noise is kept, and the sentence says why."""
    log = _log(seed=0, n_poses=2)
    p, q, est, _ = _estimate(log)
    assert not est.estimated and q is p
    assert "too little to estimate" in est.sentence()


def test_an_estimate_at_the_bound_is_reported():
    """Measurements 20x noisier than stated, bound 10x: the estimate stops at the bound and says so."""
    log = _log(seed=0, meas_noise_scale=20.0)
    cfg = OptimizeConfig(noise={"estimate_bound": 4.0})
    p = prepare(log, cfg)
    members = [np.flatnonzero(log.measurements["gt_object"].to_numpy() == k) for k in range(15)]
    ii, jj = tracklet_pairs([m[:6] for m in members])  # first few detections of each object: one pass
    est = fit_noise(p, p.odometry, ii, jj, 4.0)
    assert any(b.startswith("meas_sigma") for b in est.at_bound)
    assert "at the bound" in est.sentence()
    assert est.meas_sigma == pytest.approx(0.4, rel=1e-6)


def test_closure_pairs_join_consecutive_passes_of_one_object():
    """The last detection of a pass pairs with the first of the object's next pass, never within a pass."""
    assign = np.array([0, 0, 0, 0, 1, 1, -1])
    passes = np.array([0, 0, 1, 1, 2, 2, 3])
    frames = np.array([0, 1, 5, 6, 2, 3, 4])
    ii, jj = closure_pairs(assign, passes, frames)
    assert list(zip(ii.tolist(), jj.tolist(), strict=True)) == [(1, 2)]


def test_np_graph_writes_its_estimate_and_the_metrics_compare_it():
    """np-graph's MapResult carries the estimate; the metrics give it beside the stated and the drawn noise."""
    log = _log(seed=1, meas_noise_scale=1.5)
    res = optimize(log, log.odometry, OptimizeConfig())
    assert res.noise is not None and res.noise["estimated"]
    met = evaluate(res, log)
    assert met["stated_meas_sigma"] == pytest.approx(0.1)
    assert met["noise_ratio_meas_sigma"] == pytest.approx(1.0, abs=0.1)
    assert met["n_objects"] == 15 and met["matched"] == 15
    off = optimize(log, log.odometry, OptimizeConfig(noise={"estimate": False}))
    assert not off.noise["estimated"] and "noise_meas_sigma" not in evaluate(off, log)


# -- decisions undone after the solve -----------------------------------------------------------------------


def test_a_pass_that_misses_its_object_is_detached():
    """Two passes of one object agree; a third, put on it 1 m away, is detached into an object of its own."""
    log = _log(seed=0)
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    gt = p.gt_object
    obj = int(np.bincount(gt[gt >= 0]).argmax())
    mine = np.flatnonzero(gt == obj)
    other = np.flatnonzero(gt == (obj + 1) % 15)[:8]
    assign = np.full(len(gt), -1)
    assign[mine] = 0
    passes = np.zeros(len(gt), dtype=np.int64)
    passes[mine[len(mine) // 2:]] = 1
    passes[other] = 2
    sol0 = solve(p, p.odometry, assign, cfg)
    kept, n0 = undo_inconsistent(p, sol0, assign, passes, cfg.local_sigma, 1e-4)
    assert n0 == 0
    np.testing.assert_array_equal(kept, assign)
    wrong = assign.copy()
    wrong[other] = 0
    sol = Solution(sol0.poses, {0: sol0.locations[0]}, 0.0, sol0.graph)
    out, n = undo_inconsistent(p, sol, wrong, passes, cfg.local_sigma, 1e-4)
    assert n == 1 and len(np.unique(out[other])) == 1 and out[other][0] not in (0, -1)
    np.testing.assert_array_equal(out[mine], 0)
    assert undo_inconsistent(p, sol, wrong, passes, cfg.local_sigma, 0.0)[1] == 0


# -- the oracle -----------------------------------------------------------------------------------------------


def test_oracle_keeps_the_better_basin():
    """The oracle's graph error is at most batch LM's from dead reckoning on the same association and noise."""
    log = _log(seed=1, detection_offset=1, meas_noise_scale=1.5, odom_noise_scale=1.5)
    cfg = OptimizeConfig(method="oracle")
    res: MapResult = optimize(log, log.odometry, cfg)
    p = prepare(log, cfg)
    batch = solve(p, p.odometry, p.gt_object.astype(np.int64), cfg)
    assert float(res.iterations["graph_error"].iloc[-1]) <= batch.error * (1 + 1e-9)


def _looks_with_a_shared_error(sigma: float, seed: int = 0):
    """The paper preset (true association) as a detector of partial views gives it: the scatter within a pass a
    third of the stated noise, and each pass's detections moved by one error of its own (world, `sigma` per
    axis)."""
    log = _log(seed=seed, meas_noise_scale=0.3)
    p, _, _, tr = _estimate(log)
    poses = p.odometry.copy()
    yaw = 2.0 * np.arctan2(poses[p.frame_index, 5], poses[p.frame_index, 6])
    b = np.random.default_rng(seed).normal(0.0, sigma, (int(tr.of.max()) + 1, 2))[tr.of]
    c, s = np.cos(yaw), np.sin(yaw)  # the world error in each detection's sensor frame
    off = p.offset.copy()
    off[:, 0] += c * b[:, 0] + s * b[:, 1]
    off[:, 1] += -s * b[:, 0] + c * b[:, 1]
    return replace(p, offset=off, _factors={}), poses, tr, p.gt_object.astype(np.int64)


@pytest.mark.parametrize("sigma", [0.0, 0.2])
def test_an_error_a_pass_shares_is_found_and_weighed_by_the_pass(sigma):
    """Passes that share an error: its sigma is estimated (within 35 %; none where there is none) without the
    odometry taking it for drift (the paper's 0.01 rad within 25 %), and each pass's factors are widened so the
    pass counts as its mean: C (s_c + n s_b) for a pass of n detections. A log whose scatter within passes is its
    stated noise is not searched for one (a wrong loop closure must not pass for it)."""
    p, poses, tr, gt = _looks_with_a_shared_error(sigma)
    est = estimate_with_closures(p, poses, tr, gt, OptimizeConfig())
    if sigma == 0.0:
        assert est.look_scale == 0.0 and with_noise(p, est, tr.of).graph_cov is None
        return
    assert est.look_sigma() == pytest.approx(sigma, rel=0.35)
    assert est.odom_sigma_theta == pytest.approx(0.01, rel=0.25)
    assert "a pass shares an error" in est.sentence()
    q = with_noise(p, est, tr.of)
    n = np.bincount(tr.of)[tr.of]
    scale = q.cov[:, 0, 0] / p.cov[:, 0, 0]
    np.testing.assert_allclose(q.graph_cov[:, 0, 0], q.cov[:, 0, 0] * (scale + n * est.look_scale) / scale)
    off = estimate_with_closures(p, poses, tr, gt, OptimizeConfig(noise={"look_error": False}))
    assert off.look_scale == 0.0
    honest = _log(seed=0, meas_noise_scale=1.5)  # noisier than stated within passes: no room for a shared error
    q, _, _, tr2 = _estimate(honest)
    assert estimate_with_closures(q, q.odometry, tr2, q.gt_object.astype(np.int64), OptimizeConfig()).look_scale == 0.0


def test_with_noise_leaves_the_stated_problem_alone():
    """A problem with another noise shares nothing mutable with the stated one (its factor cache is its own)."""
    log = _log(seed=0, n_poses=200)
    p = prepare(log, OptimizeConfig())
    p.odometry_step(1)
    from npslam_cli.core.optimize.noise import stated_noise

    q = with_noise(p, stated_noise(p))
    assert q._factors == {} and p._factors


# -- the odometry's noise from the solved graph (components.py) -------------------------------------------------


def _dense_redundancy(g, planar):
    """The odometry rows' redundancy and squared residuals from the dense hat matrix J (J^T J)^-1 J^T."""
    from npslam_cli.core.optimize.components import odometry_rows

    factors = g.whitened_factors()
    cols: dict[tuple[str, int], int] = {}
    for _, keys, _, _ in factors:
        for key in keys:
            cols.setdefault(key, 0)
    q, d = (3, 2) if planar else (6, 3)
    off = 0
    for key in cols:
        cols[key] = off
        off += q if key[0] == "x" else d
    blocks, b_all, groups = [], [], []
    for kind, keys, A, b in factors:
        J = np.zeros((len(b), off))
        c = 0
        for key in keys:
            w = q if key[0] == "x" else d
            J[:, cols[key]:cols[key] + w] = A[:, c:c + w]
            c += w
        blocks.append(J)
        b_all.append(b)
        groups += odometry_rows(planar) if kind == "odometry" else [kind] * len(b)
    J, b, groups = np.vstack(blocks), np.concatenate(b_all), np.array(groups)
    hat = np.einsum("ij,jk,ik->i", J, np.linalg.inv(J.T @ J), J)
    return {grp: (float((b[groups == grp] ** 2).sum()), float((1 - hat[groups == grp]).sum())) for grp in ("xy", "theta")}


@pytest.mark.parametrize("kw", [{"preset": "paper", "seed": 2, "n_poses": 150, "odom_noise_scale": 2.0},
                                {"preset": "office3d", "seed": 1, "n_poses": 80}])
def test_graph_components_equal_the_dense_hat_matrix(kw):
    """The chain's sweeps give the odometry rows' redundancy and residuals the dense hat matrix gives (planar and
    SE(3)), on a graph solved with the true association."""
    from npslam_cli.core.optimize.components import variance_components

    log = _log(**kw)
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    assign = log.measurements.set_index("det")["gt_object"].loc[p.det].to_numpy()
    sol = solve(p, p.odometry.copy(), assign, cfg)
    got = variance_components(sol.graph)
    want = _dense_redundancy(sol.graph, p.planar)
    assert got is not None and got.left_out == 0
    for grp in ("xy", "theta"):
        assert got.sums[grp] == pytest.approx(want[grp][0], rel=1e-9)
        assert got.redundancy[grp] == pytest.approx(want[grp][1], rel=1e-6)
        assert 0 < got.redundancy[grp] < got.rows[grp]


def test_np_graph_takes_the_odometry_noise_from_its_graph():
    """Odometry drawn at 2x the stated: np-graph's reported odometry sigmas come from its solved graph's residuals
    (the note says so), within 25 % of the drawn ones, and its map is solved with them."""
    log = _log(seed=4, odom_noise_scale=2.0)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    est, drawn = res.noise["estimate"], log.dataset["drawn_noise"]
    assert "solved graph's residuals" in res.noise["note"]
    for k in ("odom_sigma_xy", "odom_sigma_theta"):
        assert est[k] / drawn[k] == pytest.approx(1.0, abs=0.25), (k, est[k], drawn[k])


def test_odometry_noise_read_with_the_measurements_as_they_scatter():
    """Measurements drawn at half the stated noise (merely overstated: the model keeps the stated): the odometry's
    variance components are read on a graph that weighs the measurements as they scatter. Weighed at the stated,
    the solve put the loops' misclosure on them and this seed's odometry read 0.68x / 0.82x its drawn noise."""
    log = _log(seed=2, meas_noise_scale=0.5)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    est, drawn = res.noise["estimate"], log.dataset["drawn_noise"]
    assert res.noise["meas_floored"]  # the map keeps the stated measurement noise
    for k in ("odom_sigma_xy", "odom_sigma_theta"):
        assert est[k] / drawn[k] == pytest.approx(1.0, abs=0.15), (k, est[k], drawn[k])


def test_a_graph_too_large_for_its_components_keeps_the_pairs_estimate(monkeypatch):
    """Above the dense bound (the 100-tile log's 68,834 poses x 1,500 objects) the components are not computed:
    the pairs' odometry estimate stands and the note says why."""
    from npslam_cli.core.optimize import components

    monkeypatch.setattr(components, "MAX_DENSE", 0)
    log = _log(seed=4, odom_noise_scale=2.0)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    assert "odometry from detection pairs" in res.noise["note"]
    assert "solved graph's residuals" not in res.noise["note"]


def test_the_association_weighs_a_pass_as_the_graph_does():
    """With an error each pass shares (0.2 m per pass on the paper's scene, the scatter within passes a third of the
    stated), the CRP sweeps compare a detection with an object by its own noise and its pass's shared error, and the
    object by its factors' covariances (looks.py), as the graph does: from the true association they move almost
    nothing. With each detection's own noise alone (the model before) they took the passes apart into 45 objects,
    which the merges scored on the graph's marginals put together again, round after round (the kitchen's
    refinement did that until max_iters)."""
    from npslam_cli.core.optimize.associate import AssociationInput, associate, n_moved

    p, poses, tr, gt = _looks_with_a_shared_error(0.2)
    cfg = OptimizeConfig()
    q = with_noise(p, estimate_with_closures(p, poses, tr, gt, cfg), tr.of)
    assert q.shared_cov is not None
    alpha = dirichlet_prior(len(q.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(q.label, q.score, len(q.classes), cfg.soft_counts)
    w, c = q.world(poses, shared=True)

    def sweeps(cov, factor_cov):
        inp = AssociationInput(w, cov, q.label, q.score, ev, alpha, cfg.dp_concentration,
                               base_log_density(w, cfg.base_margin), cfg.gate_chi2, cfg.soft_counts, q.frame_index,
                               factor_cov)
        return associate(inp, gt, cfg.max_sweeps).assignment

    kept = sweeps(c, q.world(poses, factors=True)[1])
    assert n_moved(gt, kept) <= 0.05 * len(gt) and abs(len(np.unique(kept)) - 15) <= 2
    apart = sweeps(q.world(poses)[1], None)
    assert n_moved(gt, apart) > 0.3 * len(gt)


def test_an_association_made_with_too_low_a_noise_is_made_again():
    """hard, both noises drawn at 1.5x the stated, seed 2: the tracklets read the odometry's rotation at 0.84x the
    drawn, the first loop closures at 1.01x; kept at a 20 % change, the association made with the lower noise merged
    two objects and bent the trajectory past dead reckoning (20 objects, ATE 1.62 m against ol's 1.30 m). Made again
    with the corrected noise: the 15 objects and the oracle's ATE."""
    log = _log(preset="hard", seed=2, meas_noise_scale=1.5, odom_noise_scale=1.5)
    res = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    ora = optimize(log, log.odometry, OptimizeConfig(method="oracle"))
    e, eo = evaluate(res, log), evaluate(ora, log)
    assert e["n_objects"] == 15 and e["matched"] == 15, e
    assert e["ate_rmse"] <= 1.2 * eo["ate_rmse"], (e["ate_rmse"], eo["ate_rmse"])


@pytest.mark.parametrize("d", [2, 3])
def test_fisher_scoring_is_the_ml_of_the_variance_components(d):
    """On pairs drawn from cov(r_p) = sum_m theta_m B_mp: the scoring stops where the score is zero (0.5 sum y^T B_m y
    = 0.5 sum tr(C^-1 B_m)), its F is 0.5 sum tr(C^-1 B_m C^-1 B_n) over the pairs kept, and theta is near the drawn."""
    from npslam_cli.core.optimize.noise import _fisher_scoring

    rng = np.random.default_rng(d)
    P, truth = 3000, np.array([0.5, 2.0, 1.0])
    X = rng.normal(size=(3, P, d, d))
    B = X @ np.swapaxes(X, 2, 3) / d
    C = np.tensordot(truth, B, axes=1)
    r = np.einsum("pij,pj->pi", np.linalg.cholesky(C), rng.normal(size=(P, d)))
    theta, F, keep = _fisher_scoring(r, B, np.ones(3), np.full(3, 1e-3), np.full(3, 1e3), d)
    Ci = np.linalg.inv(np.tensordot(theta, B, axes=1))[keep]
    Bk = B[:, keep]
    A = Ci[None] @ Bk
    naive = 0.5 * np.einsum("mpij,npji->mn", A, A)
    np.testing.assert_allclose(F, naive, rtol=1e-3)  # (F is the last iteration's, one step before theta)
    y = np.einsum("pij,pj->pi", Ci, r[keep])
    score = 0.5 * np.einsum("pi,mpij,pj->m", y, Bk, y) - 0.5 * np.einsum("pij,mpji->m", Ci, Bk)
    assert np.all(np.abs(score) <= 1e-3 * np.abs(0.5 * np.einsum("pij,mpji->m", Ci, Bk)))
    se = np.sqrt(np.diag(np.linalg.inv(naive)))
    assert np.all(np.abs(theta - truth) <= 4 * se)
    assert keep.mean() > 0.98

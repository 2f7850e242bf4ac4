"""np-graph's parts (joint compatibility, drift, tracklets, merge odds, incremental solve) and its
acceptance on the aliasing, mu2016, hard and tiles presets."""

from __future__ import annotations

from functools import cache
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from npslam_cli.config import OptimizeConfig, SimulateConfig
from npslam_cli.core.class_model import dirichlet_prior, label_evidence
from npslam_cli.core.geometry import POSE_COLUMNS
from npslam_cli.core.optimize import optimize, prepare
from npslam_cli.core.optimize.closures import NEW, Pending, decide, score
from npslam_cli.core.optimize.negative import MAX_UNSEEN, Evidence, View
from npslam_cli.core.optimize.problem import base_log_density, extent_prior, solve, solve_incremental
from npslam_cli.core.optimize.scores import Drift, merge_log_odds
from npslam_cli.core.optimize.tracklets import build_tracklets
from npslam_cli.core.optimize.view import VIEW_MARGIN, VIEW_REFRESH, PoseSketch
from npslam_cli.io.artifacts import MapResult, MeasurementLog
from npslam_cli.reporting.metrics import evaluate
from npslam_cli.sources.simulate import noisy_odometry, simulate

D = 2
LOG_ODDS = OptimizeConfig().closure_log_odds  # 4.6 = 100:1
NEW_SCORE = float(np.log(1.0 / 150.0))  # log beta + log p0: beta = 1, a 15 m x 10 m office (class terms equal)


# -- 1. closures.decide, synthetic ------------------------------------------------------------------------

CHAIRS = np.array([[1.2 * i, 0.0] for i in range(4)])  # objects 0-3: a row of identical chairs
PLANT = np.array([1.8, 2.0])  # object 4: the one distinct object
OBJECTS = {**{i: CHAIRS[i] for i in range(4)}, 4: PLANT}
SHIFT = np.array([1.2, 0.0])  # the common drift: every tracklet sits one chair spacing short of its object


def _group(tracks: list[tuple[int, list[int]]], sigma_delta: float = 1.5, s: float = 0.1,
           new_score: float = NEW_SCORE) -> tuple[list[Pending], np.ndarray, set[tuple[int, int]]]:
    """Pending tracklets (true object, candidates) observed with the common drift SHIFT, the shared-drift
    covariance G = ones((n, n)) kron sigma_delta^2 I over all n pairings, and every pair co-visible."""
    pend, b = [], 0
    for true, cands in tracks:
        at = OBJECTS[true] - SHIFT
        r = np.array([OBJECTS[c] - at for c in cands])
        S = np.repeat((s**2 * np.eye(D))[None], len(cands), axis=0)
        pend.append(Pending(new_score, list(cands), np.zeros(len(cands)), r, S, np.arange(b, b + len(cands)),
                            frozenset({100})))
        b += len(cands)
    G = np.kron(np.ones((b, b)), sigma_delta**2 * np.eye(D))
    conflicts = {(i, j) for i in range(len(pend)) for j in range(i + 1, len(pend))}
    return pend, G, conflicts


def test_decide_distinct_object_resolves_shifted_row():
    """Chairs 1-3 plus the plant, all drifted by one chair spacing: the plant rules out "shifted by one",
    so the decision is the true pairing and every choice is certain."""
    pend, G, conflicts = _group([(1, [0, 1, 2, 3]), (2, [0, 1, 2, 3]), (3, [0, 1, 2, 3]), (4, [4])])
    dec = decide(pend, G, LOG_ODDS, conflicts)
    assert dec.choice == [1, 2, 3, 4]
    assert all(dec.certain)
    assert dec.margin > LOG_ODDS
    # the shifted chairs (residual 0) are far worse jointly with the plant, paired or left new
    top = score(pend, G, [1, 2, 3, 4])
    assert score(pend, G, [0, 1, 2, 4]) < top - 10 * LOG_ODDS
    assert score(pend, G, [0, 1, 2, NEW]) < top - LOG_ODDS


def test_decide_chairs_alone_stay_ambiguous():
    """The same chairs without the plant: the true and the shifted pairing are both close, so no chair is certain."""
    pend, G, conflicts = _group([(1, [0, 1, 2, 3]), (2, [0, 1, 2, 3]), (3, [0, 1, 2, 3])])
    true, shifted = score(pend, G, [1, 2, 3]), score(pend, G, [0, 1, 2])
    assert abs(true - shifted) < 1.0
    dec = decide(pend, G, LOG_ODDS, conflicts)
    assert dec.choice in ([1, 2, 3], [0, 1, 2])
    assert dec.margin < LOG_ODDS
    assert not any(dec.certain)


def test_decide_four_chairs_count_decides():
    """All four chairs re-observed: shifted by one leaves an end chair unpaired (a new object at p0), so the
    true pairing wins clearly even without the plant (the pairing count, not the geometry, decides here)."""
    pend, G, conflicts = _group([(i, [0, 1, 2, 3]) for i in range(4)])
    dec = decide(pend, G, LOG_ODDS, conflicts)
    assert dec.choice == [0, 1, 2, 3] and all(dec.certain)
    # with a new object nearly as likely as a pairing, the end chair no longer settles it
    pend, G, conflicts = _group([(i, [0, 1, 2, 3]) for i in range(4)], new_score=0.0)
    assert not any(decide(pend, G, LOG_ODDS, conflicts).certain)


def _planar_poses(xyt: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(xyt), 1, 1))
    c, s_ = np.cos(xyt[:, 2]), np.sin(xyt[:, 2])
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s_, s_, c
    T[:, :2, 3] = xyt[:, :2]
    return T


def _stub_replay(T: np.ndarray, dets: list[tuple[int, np.ndarray]], sensor_range: float = 10.0, p_detect: float = 0.9,
                 objects: dict[int, np.ndarray] | None = None):
    """The little of `_Replay` that `negative.View` and `negative.Evidence` read: solved poses T, detections
    (frame, world point), and mapped objects (id -> position) of 200 real-label detections each."""
    frame_index = np.array([f for f, _ in dets], dtype=np.int64)
    world = np.array([np.append(w, 0.0) for _, w in dets]).reshape(-1, 3)
    offset = np.einsum("nji,nj->ni", T[frame_index, :3, :3], world - T[frame_index, :3, 3])
    p = SimpleNamespace(sensor_range=sensor_range, sensor_fov=np.radians(70.0), p_detect=p_detect,
                        frame_index=frame_index, offset=offset, planar=True, odometry=np.zeros((len(T), 7)))
    objects = objects or {}
    counts = np.zeros((max(objects, default=0) + 1, 2))
    counts[:, 1] = 200.0
    rp = SimpleNamespace(p=p, now=len(T), g=SimpleNamespace(solved_positions=lambda n: T[:n, :2, 3].copy()),
                         pose_matrices=lambda frames: T[frames],
                         cfg=SimpleNamespace(pass_gap=10), alpha=np.array([0.5, 1.0]),
                         ev=np.tile([0.0, 1.0], (len(dets), 1)), position=lambda k: objects[k],
                         ix=SimpleNamespace(counts=counts))
    sketch = PoseSketch(p)
    rp.view = lambda: View(rp, sketch)
    return rp


def test_negative_view_counts_misses():
    """A place well inside the view of 10 frames and detected near in 7 of them: 3 misses; outside the field of
    view, beyond the range, or detected in every frame: none; misses are capped at MAX_UNSEEN."""
    T = _planar_poses(np.tile([0.0, 0.0, 0.0], (12, 1)))
    rp = _stub_replay(T, [(f, np.array([3.0, 0.1])) for f in range(7)] + [(f, np.array([2.0, 0.0])) for f in range(12)])
    view = rp.view()
    pts = np.array([[3.0, 0.0], [3.0, 3.0], [9.5, 0.0], [2.0, 0.0]])
    assert view.misses(pts, np.arange(10)).tolist() == [3, 0, 0, 0]
    assert view.misses(pts[:1], np.arange(12)).tolist() == [MAX_UNSEEN]


def test_pose_sketch_is_read_again_once_closures_may_have_moved_a_pose():
    """The sketch of the solved poses (the negative evidence's prefilter) is read in full on the first view, every
    VIEW_REFRESH updates, and once the gaps of the closures and merges committed since add up to half of VIEW_MARGIN
    (how far they may have moved a pose); re-joins with gaps of the detections' noise leave it as it was read,
    and only the newly solved poses are added."""
    T = _planar_poses(np.column_stack([np.arange(12.0), np.zeros(12), np.zeros(12)]))
    reads: list[int] = []

    def solved_positions(n: int) -> np.ndarray:
        reads.append(n)
        return T[:n, :2, 3].copy()

    rp = SimpleNamespace(g=SimpleNamespace(solved_positions=solved_positions), pose_matrices=lambda frames: T[frames])
    sketch = PoseSketch(SimpleNamespace(frame_index=np.zeros(0, dtype=np.int64), odometry=np.zeros((12, 7))))
    assert sketch.positions(rp, 5)[:, 0].tolist() == [0, 1, 2, 3, 4] and reads == [5]
    T[:, 1, 3] += 0.3  # the solve moved every pose by 0.3 m
    for _ in range(4):
        sketch.moved(0.1)  # four re-joins, 0.4 m together
    xy = sketch.positions(rp, 7)
    assert reads == [5] and xy[:5, 1].tolist() == [0.0] * 5 and xy[5:, 1].tolist() == [0.3, 0.3]
    sketch.moved(0.2)  # 0.6 m since the last read: more than half the margin
    assert sketch.positions(rp, 8)[:, 1].tolist() == [0.3] * 8 and reads == [5, 8]
    sketch.moved(2 * VIEW_MARGIN)  # one long loop closed
    sketch.positions(rp, 8)
    assert reads == [5, 8, 8]
    sketch.updates = VIEW_REFRESH - 1
    sketch.positions(rp, 8)
    sketch.updates += 1
    sketch.positions(rp, 9)
    assert reads == [5, 8, 8, 9]


def test_negative_evidence_breaks_shifted_row():
    """The ambiguous row of chairs (chairs 1-3 drifted by one spacing): the robot, looking along the row, sees
    chairs 1-3; shifted by one, it should also see the mapped chair 3 at the row's far end, and does not, in
    each of the pending frames: with the negative evidence the true pairing is certain."""
    pend, G, conflicts = _group([(1, [0, 1, 2, 3]), (2, [0, 1, 2, 3]), (3, [0, 1, 2, 3])])
    frames = range(100, 105)
    for t in pend:
        t.frames = frozenset(frames)
    # frames 0-99 far away; frames 100-104 at (-1.5, 0.3) in the drifted estimate, looking along +x
    T = _planar_poses(np.array([[100.0, 100.0, 0.0]] * 100 + [[-1.5, 0.3, 0.0]] * 5))
    seen = [OBJECTS[c] - SHIFT for c in (1, 2, 3)]  # chairs 1-3 where the drifted estimate puts them
    rp = _stub_replay(T, [(f, w) for w in seen for f in frames], objects=OBJECTS)
    looks = [SimpleNamespace(t=n, upto=5, wm=w, frames=frozenset(frames)) for n, w in enumerate(seen)]
    rp.tr = SimpleNamespace(members=[np.arange(5 * n, 5 * n + 5) for n in range(3)])
    evidence = Evidence(rp, looks, pend)
    assert evidence([1, 2, 3], SHIFT) == 0.0  # chair 0 is out of view once the frames are corrected
    assert evidence([0, 1, 2], np.zeros(2)) < -LOG_ODDS  # chair 3 in view, five misses
    dec = decide(pend, G, LOG_ODDS, conflicts, evidence=evidence)
    assert dec.choice == [1, 2, 3] and all(dec.certain)
    assert not any(decide(pend, G, LOG_ODDS, conflicts).certain)


def _single(r: np.ndarray, c: float = 0.02) -> tuple[list[Pending], np.ndarray]:
    """One tracklet with one candidate (object 7) at residual r; G + S = c I."""
    pend = [Pending(NEW_SCORE, [7], np.zeros(1), np.array([r]), np.array([0.5 * c * np.eye(D)]),
                    np.array([0]), frozenset({1}))]
    return pend, 0.5 * c * np.eye(D)


def test_decide_single_near_candidate_is_certain():
    """One tracklet, one candidate 3 cm away, a big margin over "new": taken, certain; at the residual where
    joining and a new object score alike, not certain."""
    pend, G = _single(np.array([0.02, -0.02]))
    dec = decide(pend, G, LOG_ODDS)
    assert dec.choice == [7] and dec.certain == [True] and dec.margin > LOG_ODDS
    c = 0.02
    tie = np.sqrt(2.0 * c * (-np.log(2.0 * np.pi * c) - NEW_SCORE))  # log N(r; 0, cI) = NEW_SCORE
    pend, G = _single(np.array([tie, 0.0]))
    assert abs(score(pend, G, [7]) - score(pend, G, [NEW])) < 1e-6
    dec = decide(pend, G, LOG_ODDS)
    assert dec.certain == [False] and dec.margin < LOG_ODDS


def test_decide_co_visible_tracklets_never_share():
    """Two co-visible tracklets that both fit object 0 best never both get it; without the conflict they do;
    and over random groups of co-visible tracklets no object is chosen twice."""
    r0 = np.array([[0.01, 0.0], [0.6, 0.0]])  # to objects 0 and 1
    r1 = np.array([[-0.01, 0.02], [0.55, 0.02]])
    S = np.repeat((0.01 * np.eye(D))[None], 2, axis=0)
    pend = [Pending(NEW_SCORE, [0, 1], np.zeros(2), r0, S, np.array([0, 1]), frozenset({5})),
            Pending(NEW_SCORE, [0, 1], np.zeros(2), r1, S, np.array([2, 3]), frozenset({5}))]
    G = np.kron(np.ones((4, 4)), 0.04 * np.eye(D))
    free = decide(pend, G, LOG_ODDS)
    assert free.choice == [0, 0]
    apart = decide(pend, G, LOG_ODDS, {(0, 1)})
    assert apart.choice[0] != apart.choice[1] and 0 in apart.choice
    rng = np.random.default_rng(0)
    for _ in range(40):
        n, k = int(rng.integers(2, 5)), int(rng.integers(1, 4))
        objs = rng.uniform(0.0, 2.0, (k, D))
        pend, b = [], 0
        for _ in range(n):
            at = objs[int(rng.integers(k))] + rng.normal(0.0, 0.1, D)
            pend.append(Pending(NEW_SCORE, list(range(k)), rng.normal(0.0, 1.0, k), objs - at,
                                np.repeat((0.01 * np.eye(D))[None], k, axis=0), np.arange(b, b + k), frozenset({3})))
            b += k
        G = np.kron(np.ones((b, b)), 0.09 * np.eye(D))
        dec = decide(pend, G, LOG_ODDS, {(i, j) for i in range(n) for j in range(i + 1, n)})
        taken = [j for j in dec.choice if j != NEW]
        assert len(taken) == len(set(taken))


# -- 2. scores.Drift ---------------------------------------------------------------------------------------

def test_drift_matches_monte_carlo_straight_line():
    """Drift's isotropic variance equals the Monte-Carlo lateral (largest) variance of dead reckoning along a
    straight line under the simulator's odometry noise (within 25%), bounds the along-track one, is
    symmetric in (a, b) and zero for a == b."""
    n, step = 121, 0.1
    truth = np.column_stack([np.arange(n) * step, np.zeros(n), np.zeros(n)])
    cfg = SimulateConfig(odom_sigma_xy=0.02, odom_sigma_theta=0.01)
    rng = np.random.default_rng(0)
    runs = np.stack([noisy_odometry(truth, cfg, rng) for _ in range(2000)])
    drift = Drift(truth[:, :2], cfg.odom_sigma_xy, cfg.odom_sigma_theta)
    for a, b in [(0, 120), (20, 120), (0, 60), (40, 50)]:
        pa, pb = runs[:, a], runs[:, b]  # frame b in frame a's estimate (frame a's own error taken out)
        c, s = np.cos(pa[:, 2]), np.sin(pa[:, 2])
        dx, dy = pb[:, 0] - pa[:, 0], pb[:, 1] - pa[:, 1]
        lam = np.linalg.eigvalsh(np.cov(np.column_stack([c * dx + s * dy, -s * dx + c * dy]).T))
        v = float(drift.variance(a, b))
        assert abs(v - lam[-1]) <= 0.25 * lam[-1], (a, b, v, lam)
        assert v >= 0.9 * lam[0]
    fa, fb = np.array([0, 5, 30, 120]), np.array([120, 60, 30, 7])
    np.testing.assert_array_equal(drift.variance(fa, fb), drift.variance(fb, fa))
    assert float(drift.variance(17, 3)) == float(drift.variance(3, 17)) > 0.0
    assert float(drift.variance(42, 42)) == 0.0
    np.testing.assert_array_equal(drift.variance(fa, fa), np.zeros(4))


# -- 3. tracklets ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def aliasing_log() -> MeasurementLog:
    return simulate(SimulateConfig(preset="aliasing", seed=0))


@pytest.mark.parametrize("which", ["paper", "aliasing"])
def test_tracklets_are_pure(which, paper_log, aliasing_log):
    """Every tracklet holds detections of one true object (false positives aside), each detection is in
    exactly one, in time order, and there are far fewer tracklets than detections."""
    log = paper_log if which == "paper" else aliasing_log
    cfg = OptimizeConfig()
    p = prepare(log, cfg)
    poses = log.odometry.sort_values("frame")[POSE_COLUMNS].to_numpy(dtype=float)
    alpha = dirichlet_prior(len(p.classes), cfg.alpha_false, cfg.alpha_class)
    ev = label_evidence(p.label, p.score, len(p.classes), cfg.soft_counts)
    w0, _ = p.world(poses)
    tr = build_tracklets(p, poses, ev, alpha, cfg.dp_concentration, base_log_density(w0, cfg.base_margin),
                         cfg.gate_chi2, cfg.pass_gap, cfg.soft_counts)
    assert p.gt_object is not None
    n = len(p.det)
    assert len(tr) < n / 5
    allm = np.concatenate(tr.members)
    np.testing.assert_array_equal(np.sort(allm), np.arange(n))
    for k, m in enumerate(tr.members):
        assert (tr.of[m] == k).all()
        assert (np.diff(p.frame_index[m]) > 0).all()  # one detection per frame, in time order
        true = set(p.gt_object[m].tolist()) - {-1}
        assert len(true) <= 1, (k, true)


# -- 4, 5, 8. np-graph acceptance and determinism ------------------------------------------------------------

@cache
def _log(preset: str, seed: int, tiles: int = 1) -> MeasurementLog:
    kw = {"tiles": tiles} if preset == "tiles" else {}
    return simulate(SimulateConfig(preset=preset, seed=seed, **kw))


@cache
def _run(preset: str, seed: int, method: str, tiles: int = 1) -> tuple[MapResult, dict]:
    log = _log(preset, seed, tiles)
    r = optimize(log, log.odometry, OptimizeConfig(method=method))
    return r, evaluate(r, log)


@pytest.mark.parametrize("seed", [0, 1])
def test_aliasing_preset(seed):
    """The look-alike office: the 17 objects within 2, at least 16 matched, ATE within 1.5x the oracle's
    and below open loop's."""
    _, e = _run("aliasing", seed, "np-graph")
    _, oracle = _run("aliasing", seed, "oracle")
    _, ol = _run("aliasing", seed, "ol")
    assert e["n_true"] == 17
    assert abs(e["n_objects"] - 17) <= 2
    assert e["matched"] >= 16
    assert e["ate_rmse"] <= 1.5 * oracle["ate_rmse"]
    assert e["ate_rmse"] <= ol["ate_rmse"]


@pytest.mark.parametrize("seed", [2, 7])
def test_aliasing_with_more_drift_than_the_chairs_spacing(seed):
    """The look-alike office with the paper's odometry noise (drift between laps beyond the 1.2 m spacing of
    the chairs): without the sensor model's negative evidence seed 2 gave 25 objects (14 matched) and seed 7
    21 (6 matched), "shifted by one chair" closures; with it both equal the oracle."""
    cfg = SimulateConfig(preset="aliasing", seed=seed, odom_sigma_xy=0.02, odom_sigma_theta=0.01)
    log = simulate(cfg)
    e = evaluate(optimize(log, log.odometry, OptimizeConfig(method="np-graph")), log)
    oracle = evaluate(optimize(log, log.odometry, OptimizeConfig(method="oracle")), log)
    assert e["n_objects"] == 17 and e["matched"] == 17
    assert e["ate_rmse"] <= 1.5 * oracle["ate_rmse"]
    off = evaluate(optimize(log, log.odometry, OptimizeConfig(method="np-graph", p_detect=None)), log)
    assert off["n_objects"] == e["n_objects"]  # p_detect=None is the dataset's: the same run
    log.dataset["sensor"].pop("p_detect")
    # without a sensor model and with the stated noise trusted seed 7's shifted closures come back; seed 2's is a
    # near tie there (17 of 17 or 9 of 17 as the concentration moves by a third either way), so it is not asserted
    if seed == 7:
        without = evaluate(optimize(log, log.odometry, OptimizeConfig(method="np-graph", noise={"estimate": False})), log)
        assert without["matched"] < 17


def test_mu2016_simulation(shared_data):
    """The authors' simulated scene: the 15 objects, all matched, ATE within 2% of the oracle's."""
    e = _run("mu2016", 0, "np-graph")[1]
    oracle = _run("mu2016", 0, "oracle")[1]
    assert e["n_true"] == 15
    assert e["n_objects"] == 15 and e["matched"] == 15
    assert e["ate_rmse"] <= 1.02 * oracle["ate_rmse"]


def test_hard_seed_2():
    """Preset hard, seed 2: the object count within 1 of 15."""
    e = _run("hard", 2, "np-graph")[1]
    assert abs(e["n_objects"] - 15) <= 1


def test_tiles_two():
    """Two tiles of the paper's world (one odometry chain): 30 objects, ATE within 1.5x the oracle's."""
    e = _run("tiles", 0, "np-graph", 2)[1]
    oracle = _run("tiles", 0, "oracle", 2)[1]
    assert e["n_true"] == 30
    assert e["n_objects"] == 30
    assert e["ate_rmse"] <= 1.5 * oracle["ate_rmse"]


def test_np_graph_deterministic_on_aliasing():
    """np-graph twice on the aliasing seed 0: identical objects, poses and association tables."""
    a = _run("aliasing", 0, "np-graph")[0]
    log = _log("aliasing", 0)
    b = optimize(log, log.odometry, OptimizeConfig(method="np-graph"))
    pd.testing.assert_frame_equal(a.objects, b.objects, check_exact=True)
    pd.testing.assert_frame_equal(a.poses, b.poses, check_exact=True)
    pd.testing.assert_frame_equal(a.associations, b.associations, check_exact=True)


# -- 6. solve_incremental ------------------------------------------------------------------------------------

def test_solve_incremental_equals_batch(paper_log):
    """On the paper preset's true association, ISAM2-then-LM and batch LM from dead reckoning reach the same
    MAP: poses and locations within 1e-5, the same graph error."""
    cfg = OptimizeConfig(method="oracle")
    p = prepare(paper_log, cfg)
    assert p.gt_object is not None
    poses = paper_log.odometry.sort_values("frame")[POSE_COLUMNS].to_numpy(dtype=float)
    assign = p.gt_object.astype(np.int64)
    batch = solve(p, poses, assign, cfg)
    inc = solve_incremental(p, poses, assign, cfg)
    np.testing.assert_allclose(inc.poses, batch.poses, rtol=0, atol=1e-5)
    assert sorted(inc.locations) == sorted(batch.locations) == sorted(set(assign[assign >= 0].tolist()))
    for k in batch.locations:
        np.testing.assert_allclose(inc.locations[k], batch.locations[k], rtol=0, atol=1e-5)
    assert inc.error == pytest.approx(batch.error, rel=1e-7)
    # both are far from where they started: dead reckoning is not the MAP
    assert np.abs(batch.poses[:, :2] - poses[:, :2]).max() > 0.1


# -- 7. the online merge's log odds ------------------------------------------------------------------------

def test_merge_log_odds_sign():
    """One object over two: same place, class and small covariance -> large positive; 2 m apart with a 5 cm
    covariance -> very negative; different classes -> lower than the same class."""
    alpha = dirichlet_prior(3, 0.5, 0.1)

    def counts(label: int, n: int = 20) -> np.ndarray:
        return label_evidence(np.full(n, label), np.full(n, 0.9), 3, True).sum(axis=0)

    S = 0.05**2 * np.eye(D)
    log_p0 = float(np.log(1.0 / 100.0))
    chair, screen = counts(1), counts(2)
    same = merge_log_odds(np.zeros(D), S, 1, 1, chair, chair, alpha, 1.0, log_p0)
    far = merge_log_odds(np.array([2.0, 0.0]), S, 1, 1, chair, chair, alpha, 1.0, log_p0)
    other = merge_log_odds(np.zeros(D), S, 1, 1, chair, screen, alpha, 1.0, log_p0)
    assert same > 2 * LOG_ODDS
    assert far < -100.0
    assert other < same - LOG_ODDS
    # more passes make one object likelier (CRP over passes); a wider relative covariance weakens a perfect fit
    assert merge_log_odds(np.zeros(D), S, 3, 2, chair, chair, alpha, 1.0, log_p0) > same
    assert merge_log_odds(np.zeros(D), 0.5**2 * np.eye(D), 1, 1, chair, chair, alpha, 1.0, log_p0) < same


@pytest.mark.parametrize("side", [5.0, 14.0, 150.0])
def test_a_merge_scores_the_same_on_a_room_and_on_a_large_map(side):
    """The preset L failure: with beta fixed and p0 = 1 / A, two look-alikes 1.65 m apart (relative sigma 0.7 m)
    are a merge on a 110 m x 100 m map and not on the paper's room. With the concentration grown with the extent
    (`extent_prior`) the new-object weight beta p0 is the same on every map, and so is the merge's log odds."""
    alpha = dirichlet_prior(3, 0.5, 0.1)
    cup = label_evidence(np.full(6, 1), np.full(6, 0.9), 3, True).sum(axis=0)
    r, S = np.array([1.65, 0.0]), 0.7**2 * np.eye(D)
    cfg = OptimizeConfig(method="np-graph")
    w = np.array([[0.0, 0.0], [side, side]])
    big, log_p0 = extent_prior(w, cfg)
    assert big.dp_concentration * np.exp(log_p0) == pytest.approx(cfg.dp_concentration / cfg.dp_extent)
    assert log_p0 == base_log_density(w, cfg.base_margin)  # p0 itself is still uniform over the extent
    odds = merge_log_odds(r, S, 1, 1, cup, cup, alpha, big.dp_concentration, log_p0)
    room = merge_log_odds(r, S, 1, 1, cup, cup, alpha, 1.0, -np.log(cfg.dp_extent))
    assert odds == pytest.approx(room)
    assert odds < LOG_ODDS  # not a merge, on any map
    if side > 100:  # what the fixed concentration did on the big map
        assert merge_log_odds(r, S, 1, 1, cup, cup, alpha, 1.0, log_p0) > LOG_ODDS

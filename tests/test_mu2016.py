"""Baseline mu2016: the published code's rules (docs/method.md), on the paper's scene and the Stata log."""

from __future__ import annotations

import numpy as np

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.optimize import optimize, prepare
from npslam_cli.core.optimize.mu2016 import ObjectSet, sweep
from npslam_cli.reporting.metrics import trajectory_errors


def test_paper_scene_count_and_ate(paper_log):
    """A plausible object count, a smaller ATE than open loop, one history row per round, count-based classes."""
    res = optimize(paper_log, paper_log.odometry, OptimizeConfig(method="mu2016"))
    ol = optimize(paper_log, paper_log.odometry, OptimizeConfig(method="ol"))
    assert 15 <= len(res.objects) <= 60
    ate = {n: trajectory_errors(r.poses, paper_log.gt_poses)["ate_rmse"] for n, r in (("mu", res), ("ol", ol))}
    assert ate["mu"] < ate["ol"]
    assert res.iterations["iteration"].tolist() == list(range(6))
    assert res.iterations["n_objects"].iloc[0] == len(paper_log.measurements)
    assert sorted(res.iteration_objects["iteration"].unique()) == list(range(6))
    objs = res.objects
    assert (objs["p_false"] == 0).all() and objs["n_measurements"].sum() == len(paper_log.measurements)
    probs = objs[[f"p_{c}" for c in paper_log.dataset["classes"]]].to_numpy()
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    assert (objs["label"].to_numpy() == np.array(paper_log.dataset["classes"])[probs.argmax(axis=1)]).all()


def test_tree_scoring_equals_brute_force():
    """The k-d-tree-bounded best object is the brute-force one, for queries and for whole sweeps."""
    rng = np.random.default_rng(3)
    n, C = 300, 4
    pts = rng.uniform(0, 4, size=(n, 2))
    labels = rng.integers(0, C, size=n)
    objs = ObjectSet(pts[:60], labels[:60], C)
    for k in range(60, n):  # grow some counts so that radii differ by label
        j = int(rng.integers(0, objs.n))
        objs.join(j, int(labels[k]))
    objs.rebuild()
    for x, lab in zip(rng.uniform(-0.5, 4.5, size=(500, 2)), rng.integers(0, C, size=500), strict=True):
        assert objs.best(x, int(lab), 0.9) == objs.best_brute(x, int(lab), 0.9)
    world = pts + rng.normal(0, 0.05, size=pts.shape)
    a_tree, a_brute = np.arange(n), np.arange(n)
    o_tree, o_brute = ObjectSet(pts, labels, C), ObjectSet(pts, labels, C)
    for _ in range(3):
        c_tree = sweep(o_tree, a_tree, world, labels, 0.9)
        c_brute = sweep(o_brute, a_brute, world, labels, 0.9, brute=True)
        assert c_tree == c_brute
        np.testing.assert_array_equal(a_tree, a_brute)
    assert len(np.unique(a_tree)) < n


def test_sweep_rules_by_hand():
    """Two close detections of one label merge, a different label does not, a far one starts its own object."""
    world = np.array([[0.0, 0.0], [0.05, 0.0], [0.02, 0.0], [3.0, 0.0]])
    labels = np.array([0, 0, 1, 0])
    objs = ObjectSet(world, labels, 2)
    assign = np.arange(4)
    sweep(objs, assign, world, labels, 0.9)
    assert assign[0] == assign[1] and len({assign[0], assign[2], assign[3]}) == 3
    assert objs.counts[assign[0]].tolist() == [2, 0]


def test_stata_3d_one_round(shared_data):
    """The authors' Stata office log (SE(3), 3D points) runs one round and merges detections."""
    from npslam_cli.sources.datasets import load_dataset

    log = load_dataset(shared_data / "mu2016_stata_objects")
    cfg = OptimizeConfig(method="mu2016", mu2016_rounds=1)
    p = prepare(log, cfg)
    assert not p.planar
    res = optimize(log, log.odometry, cfg)
    assert len(res.iterations) == 2
    assert len(log.dataset["classes"]) < len(res.objects) < len(log.measurements) // 2
    assert np.isfinite(res.poses[["x", "y", "z"]].to_numpy()).all()
    assert (res.associations["object"] >= 0).all()

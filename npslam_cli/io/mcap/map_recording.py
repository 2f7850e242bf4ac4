"""map.mcap (`write_map_mcap`, `write_report_mcap`): a map's objects, each iteration's on a topic of its
own, the trajectory, /tf and the ground truth, at the recording's last stamp."""

from __future__ import annotations

import heapq
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from npslam_cli.core.geometry import POSE_COLUMNS, from_matrices, to_matrices
from npslam_cli.io import cdr
from npslam_cli.io.artifacts import MapResult, MeasurementLog
from npslam_cli.io.mcap.frames import GROUND_TRUTH, MAP, ODOM, _static, ground_truth_edge, recording_span, sensor_frame
from npslam_cli.io.mcap.markers import SIGMA, drawn, object_markers, object_scene, path_message
from npslam_cli.io.mcap.messages import MARKERS, PATH, POSE_STAMPED, SCENE, TF
from npslam_cli.io.mcap.writer import Msg, Writer, _ns


def _map_stream(result: MapResult, log: MeasurementLog, gt_alignment: np.ndarray | None, prefix: str = "",
                frames: str = "") -> Iterator[Msg]:
    """One run's messages in log-time order. Topics under `prefix`, frames `{frames}odom`, `{frames}<sensor>` and
    `{frames}ground_truth` (the report gives each method its own); `map` is every method's (their
    estimates share the gauge of the first pose)."""
    classes = list(log.dataset["classes"])
    odom, cam, gt = f"{frames}{ODOM}", f"{frames}{sensor_frame(log)}", f"{frames}{GROUND_TRUTH}"
    t0, t1 = recording_span(log)
    end = _ns(t1)
    if log.gt_poses is not None or log.gt_objects is not None:
        yield _ns(t0), "/tf_static", TF, _static(*cdr.stamp(t0), [ground_truth_edge(gt_alignment, gt)])
    poses = result.poses
    est = poses[POSE_COLUMNS].to_numpy(dtype=float)
    odo = log.odometry.drop_duplicates("frame").set_index("frame").reindex(poses["frame"])[POSE_COLUMNS].to_numpy(dtype=float)
    have = np.isfinite(odo).all(axis=1)
    map_odom = np.full_like(est, np.nan)
    if have.any():  # T_map_odom = T_map_cam (the estimate) * T_odom_cam (the odometry)^-1
        map_odom[have] = from_matrices(to_matrices(est[have]) @ np.linalg.inv(to_matrices(odo[have])))
    mo, ob, cb = MAP.encode(), odom.encode(), cam.encode()
    for t, row, a, b, ok in zip(poses["stamp"].to_numpy(dtype=float).tolist(), est.tolist(), map_odom.tolist(), odo.tolist(),
                                have.tolist(), strict=True):
        sec, nsec = cdr.stamp(t)
        if ok:
            yield _ns(t), "/tf", TF, cdr.transforms(sec, nsec, [(mo, ob, tuple(a)), (ob, cb, tuple(b))])
        yield _ns(t), f"{prefix}/trajectory/pose", POSE_STAMPED, cdr.pose_stamped(mo, sec, nsec, tuple(row))
    yield end, f"{prefix}/trajectory", PATH, path_message(poses, MAP)
    if result.iteration_objects is not None:
        for it, objs in result.iteration_objects.groupby("iteration"):
            yield end, f"{prefix}/iterations/{int(it)}/objects", MARKERS, object_markers(objs, classes, t1)
    shapes = drawn(result.objects)
    yield end, f"{prefix}/objects", MARKERS, object_markers(result.objects, classes, t1, shapes=shapes)
    yield end, f"{prefix}/objects/scene", SCENE, object_scene(result.objects, classes, t1, shapes=shapes)
    if log.gt_poses is not None:
        yield end, f"{prefix}/ground_truth/path", PATH, path_message(log.gt_poses, gt)
    if log.gt_objects is not None:
        yield end, f"{prefix}/ground_truth/objects", MARKERS, object_markers(log.gt_objects, classes, t1, gt)


def _run_metadata(result: MapResult, gt_alignment: np.ndarray | None) -> dict[str, str]:
    """What a viewer cannot draw: the iterations (objects, inliers, graph error per iteration), the ellipsoids'
    sigma and the ground truth's alignment."""
    out = {"method": result.method, "ellipsoid_sigma": f"{SIGMA:g}",
           "ground_truth_alignment": json.dumps(None if gt_alignment is None else np.asarray(gt_alignment).tolist())}
    if result.iterations is not None:
        out["iterations"] = result.iterations.to_json(orient="records", double_precision=10)
    return out


def write_map_mcap(result: MapResult, log: MeasurementLog, path: Path, gt_alignment: np.ndarray | None = None) -> None:
    """One run's map on the recording's clock: /tf (map -> odom -> sensor at every pose), /trajectory/pose
    (PoseStamped per pose, what `evo_traj mcap` reads); at the last stamp /trajectory (Path), /objects
    (MarkerArray ellipsoids and labels), /objects/scene (foxglove SceneUpdate), /iterations/<k>/objects, and
    the ground truth (frame ground_truth, tied to map on /tf_static by the inverse of `gt_alignment`, the 4x4
    taking the map to the ground truth's frame; None: the same frame)."""
    with open(path, "wb") as f:
        w = Writer(f)
        for t, topic, name, data in _map_stream(result, log, gt_alignment):
            w.raw(topic, name, data, t)
        w.metadata("npslam", _run_metadata(result, gt_alignment))
        w.finish()


def write_report_mcap(results: dict[str, MapResult], log: MeasurementLog, path: Path,
                      gt_alignments: dict[str, np.ndarray | None] | None = None) -> None:
    """Every method of a report in one recording, each as `write_map_mcap` has it with topics under /<method>/ and
    frames <method>/odom, <method>/<sensor> and <method>/ground_truth (the ground truth once per method, tied to
    map by that method's alignment from `gt_alignments`), merged in log-time order."""
    aligns = gt_alignments or {}
    with open(path, "wb") as f:
        w = Writer(f)
        streams = [_map_stream(r, log, aligns.get(name), f"/{name}", f"{name}/") for name, r in results.items()]
        for t, topic, msg, data in heapq.merge(*streams, key=lambda m: m[0]):
            w.raw(topic, msg, data, t)
        for name, r in results.items():
            w.metadata(f"npslam/{name}", _run_metadata(r, aligns.get(name)))
        w.finish()

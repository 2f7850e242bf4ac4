"""The real-kitchen reproduction's table (`make reproduce-kitchen`): ATE per odometry and method from the
reports, the VO map against the reference map, and the measurements' scatter with the true poses.

The reference map is np-graph's with the true trajectory (`--odometry groundtruth`): the objects found when
the poses are right. The VO map (np-graph with the RGB-D odometry) is put in the ground truth's frame by the
SE(3) alignment of its trajectory to the ground truth (the one its ATE uses), then its objects are matched to
the reference objects one to one (Hungarian, scipy) within `gate` m.

`python -m npslam_cli.sources.ingest.kitchen RUNS` (RUNS holds vo/, drift/ and gt/, each with log/,
optimize-<method>/ and report/).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from npslam_cli.errors import InputError
from npslam_cli.io.artifacts import read_log, read_map

METHODS = ("ol", "r-slam", "nn", "mu2016", "np-graph")
ODOMETRY = {"vo": "`rgbd` (the project's RGB-D VO)", "drift": "ground truth + drift (0.3 m at the end)",
            "gt": "`groundtruth`"}


def report_metrics(run: Path, target: str = "reproduce-kitchen") -> dict[str, Any]:
    """The metrics of `run`'s report, per method."""
    path = run / "report" / "metrics.json"
    if not path.is_file():
        raise InputError(path, f"not found (run make {target})")
    data = json.loads(path.read_text())
    return dict(data.get("methods", data))


def map_against_reference(run: Path, reference: Path, gate: float = 0.3) -> dict[str, Any]:
    """Objects of np-graph's map of `run` and of the reference map, and how many reference objects have a
    map object within `gate` m after the trajectory's SE(3) alignment to the ground truth."""
    from scipy.optimize import linear_sum_assignment

    from npslam_cli.reporting.metrics import alignment

    log = read_log(run / "log")
    est, ref = read_map(run / "optimize-np-graph"), read_map(reference / "optimize-np-graph")
    if log.gt_poses is None:
        raise InputError(run / "log", "no ground truth")
    _, T_est = alignment(est.poses, log.gt_poses, "always")
    T = np.eye(4) if T_est is None else np.asarray(T_est)
    p = est.objects[["x", "y", "z"]].to_numpy(dtype=float) @ T[:3, :3].T + T[:3, 3]
    q = ref.objects[["x", "y", "z"]].to_numpy(dtype=float)
    d = np.linalg.norm(q[:, None, :] - p[None, :, :], axis=2)
    cost = np.where(d <= gate, d, 1e6)
    r, c = linear_sum_assignment(cost)
    matched = int(np.sum(d[r, c] <= gate))
    return {"objects": len(p), "reference_objects": len(q), "matched": matched,
            "count_ok": abs(len(p) - len(q)) <= 0.15 * len(q), "matched_ok": matched >= 0.85 * len(q)}


def table(runs: Path) -> str:
    """The Markdown tables of the reproduction."""
    from npslam_cli.sources.ingest.scatter import markdown, measurement_scatter

    lines = ["| odometry | " + " | ".join(METHODS) + " |", "|---|" + "---:|" * len(METHODS)]
    for key, name in ODOMETRY.items():
        if not (runs / key).is_dir():
            continue
        m = report_metrics(runs / key)
        cells = []
        for meth in METHODS:
            v = m.get(meth, {})
            ate = v.get("ate_rmse")
            cells.append("-" if ate is None else f"{ate:.3f} ({v.get('n_objects', '?')})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    out = "ATE [m] after SE(3) alignment (objects in the map):\n\n" + "\n".join(lines)
    if (runs / "vo").is_dir() and (runs / "gt").is_dir():
        a = map_against_reference(runs / "vo", runs / "gt")
        out += (f"\n\nnp-graph's VO map against the reference map (np-graph, true poses): {a['objects']} objects "
                f"against {a['reference_objects']}, {a['matched']} of the reference objects within 0.3 m")
    if (runs / "gt").is_dir():
        s, _ = measurement_scatter(read_log(runs / "gt" / "log"), cut=0.5)
        out += "\n\nScatter of the measurements of one object with the true poses:\n\n" + markdown(s)
    return out


def main(argv: list[str] | None = None, module: str = "kitchen", make_table: Callable[[Path], str] = table) -> int:
    """`python -m npslam_cli.sources.ingest.<module> RUNS`: the table printed, or one error line and 1."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print(f"usage: python -m npslam_cli.sources.ingest.{module} RUNS", file=sys.stderr)
        return 1
    try:
        print(make_table(Path(args[0])))
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

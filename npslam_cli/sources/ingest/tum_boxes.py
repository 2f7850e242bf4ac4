"""The boxes-only reproduction's table (`make reproduce-tum-boxes`): two real TUM detection logs without depth
(bearings, core.bearings), their odometry the ground truth with drift drawn on it (`--odometry drifted:SEED`,
sources.ingest.drift; there are no images to run an odometry on), ATE per method and seed, and np-graph's
drifted maps against its reference map (the objects np-graph finds with `--odometry groundtruth`).

The acceptance (issue 25), checked per log and seed: np-graph's ATE at most 0.5 x dead reckoning's (ol) and at
most every other method's; with the ground truth as odometry at most 0.01 m; the drifted map's objects within
15 % of the reference's count, and 85 % of the reference's objects with one of them within 0.3 m after the
trajectory's SE(3) alignment (`kitchen.map_against_reference`).

`python -m npslam_cli.sources.ingest.tum_boxes RUNS` (RUNS/<log>/<odometry>/ with log/, optimize-<method>/ and
report/; odometry gt, d0, d1, ...).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from npslam_cli.errors import InputError
from npslam_cli.sources.ingest.kitchen import main as kitchen_main
from npslam_cli.sources.ingest.kitchen import map_against_reference, report_metrics

METHODS = ("ol", "r-slam", "nn", "mu2016", "np-graph")


def rows(runs: Path) -> list[dict[str, Any]]:
    """One row per log and odometry: each method's ATE and object count, np-graph's checks."""
    if not runs.is_dir():
        raise InputError(runs, "not a folder (run make reproduce-tum-boxes)")
    out = []
    for log in sorted(p for p in runs.iterdir() if p.is_dir()):
        for odo in sorted((p for p in log.iterdir() if (p / "report" / "metrics.json").is_file()),
                          key=lambda p: (p.name != "gt", p.name)):
            m = report_metrics(odo, "reproduce-tum-boxes")
            row: dict[str, Any] = {"log": log.name, "odometry": odo.name,
                                   **{k: m.get(k, {}).get("ate_rmse") for k in METHODS},
                                   **{f"n {k}": m.get(k, {}).get("n_objects") for k in METHODS}}
            ate, ol = row["np-graph"], row["ol"]
            if odo.name == "gt":
                row["checks"] = {"ATE <= 0.01 m": ate is not None and ate <= 0.01}
            else:
                others = [row[k] for k in METHODS if k not in ("np-graph", "ol") and row[k] is not None]
                row["checks"] = {"ATE <= 0.5 x ol": ate is not None and ol is not None and ate <= 0.5 * ol,
                                 "ATE <= every other": ate is not None and all(ate <= a for a in others)}
                if (log / "gt" / "optimize-np-graph").is_dir():
                    a = map_against_reference(odo, log / "gt")
                    row["map"] = a
                    row["checks"].update({"count within 15 %": a["count_ok"], ">= 85 % within 0.3 m": a["matched_ok"]})
            out.append(row)
    if not out:
        raise InputError(runs, "no <log>/<odometry>/report/metrics.json under it (run make reproduce-tum-boxes)")
    return out


def table(runs: Path) -> str:
    """The Markdown table of the reproduction."""
    head = "| log | odometry | " + " | ".join(METHODS) + " | np-graph map vs reference | checks |"
    lines = [head, "|---|---|" + "---:|" * len(METHODS) + "---|---|"]
    for r in rows(runs):
        cells = ["-" if r[k] is None else f"{r[k]:.3f} ({r[f'n {k}']})" for k in METHODS]
        a = r.get("map")
        ref = "-" if a is None else f"{a['objects']} for {a['reference_objects']}, {a['matched']} within 0.3 m"
        checks = ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in r["checks"].items())
        name = "ground truth" if r["odometry"] == "gt" else f"drifted:{r['odometry'].lstrip('d')}"
        lines.append(f"| {r['log']} | {name} | " + " | ".join(cells) + f" | {ref} | {checks} |")
    return "ATE [m] after SE(3) alignment (objects in the map); bearings from the boxes alone:\n\n" + "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return kitchen_main(argv, "tum_boxes", table)


if __name__ == "__main__":
    sys.exit(main())

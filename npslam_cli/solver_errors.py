"""A solver failure as a one-line error that says what to change (`explain_solver_error`): an indeterminate
variable named with the pose or object it is and the likely cause (a pose no odometry holds, an object
seen once, a covariance near singular), or None for a failure it does not know."""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

from npslam_cli.config import OptimizeConfig
from npslam_cli.core.optimize import prepare
from npslam_cli.errors import SolverError
from npslam_cli.io.artifacts import (
    MeasurementLog,
)

if TYPE_CHECKING:
    pass


_INDETERMINATE = re.compile(r"Indeterminate linear system.*?\(Symbol: ([A-Za-z])(\d+)\)", re.DOTALL)


_SINGULAR_COND = 1e8  # a covariance this badly conditioned (or with a variance below 1e-8 m²) is near-singular


def _worst_cov(cov: Any, rows: Any) -> tuple[int, Any] | None:
    """The measurement among `rows` with the worst-conditioned covariance, when it is near-singular."""
    import numpy as np

    if not len(rows):
        return None
    eig = np.linalg.eigvalsh(cov[rows])
    cond = eig[:, -1] / np.maximum(eig[:, 0], 1e-300)
    k = int(np.argmax(cond))
    if eig[k, 0] < 1e-8 or cond[k] > _SINGULAR_COND:
        return int(rows[k]), eig[k]
    return None


def explain_solver_error(exc: BaseException, log: MeasurementLog, cfg: OptimizeConfig) -> SolverError | None:
    """The SolverError for gtsam's IndeterminateLinearSystem message (Symbol: x<pose row> or l<object>), or
    None for any other error. Pose rows are the log's odometry rows (frame order); objects are the method's
    ids (the oracle's are ground-truth ids, r-slam's one landmark per class)."""
    import numpy as np

    m = _INDETERMINATE.search(str(exc))
    if m is None:
        return None
    kind, idx = m.group(1).lower(), int(m.group(2))
    p = prepare(log, cfg)
    d = p.dim
    cov = p.cov[:, :d, :d]
    frames = p.frames["frame"].to_numpy()
    det = p.det
    sig = f"odometry sigmas {p.sigma_xy:g} m, {p.sigma_theta:g} rad"

    def singular(hit: tuple[int, Any]) -> str:
        i, eig = hit
        return (f"measurement det {int(det[i])} (frame {int(frames[p.frame_index[i]])}) has a near-singular covariance "
                f"(eigenvalues {', '.join(f'{v:.3g}' for v in eig)} m²): fix its cov")

    if kind == "x" and idx < len(frames):
        what = f"pose x{idx} (log frame {int(frames[idx])})"
        rows = np.flatnonzero(p.frame_index == idx)
        links = [f"frame {int(frames[j])}" for j in (idx - 1, idx + 1) if 0 <= j < len(frames)]
        hit = _worst_cov(cov, rows)
        if hit is not None:
            why = singular(hit)
        elif max(p.sigma_xy, p.sigma_theta) > 1e3:
            why = f"its odometry links are too weak to hold it ({sig}): fix optimize.noise or dataset.json noise"
        elif not links and not len(rows):
            why = "nothing constrains it (no odometry link, no measurement)"
        else:
            why = (f"its factors are too poorly conditioned to solve ({len(rows)} measurement(s) in that frame, odometry "
                   f"link(s) to {' and '.join(links) or 'no frame'}, {sig})")
    elif kind == "l":
        if cfg.method == "oracle" and p.gt_object is not None:
            what, rows = f"ground-truth object {idx}", np.flatnonzero(p.gt_object == idx)
        elif cfg.method == "r-slam" and idx < len(p.classes):
            what, rows = f"the {p.classes[idx]} landmark (r-slam: one per class)", np.flatnonzero(p.label == idx + 1)
        else:
            what, rows = f"object l{idx} of {cfg.method}'s association", None
        hit = _worst_cov(cov, np.arange(len(det)) if rows is None else rows)
        if hit is not None:
            why = singular(hit)
        elif rows is not None and not len(rows):
            why = "no measurement is associated with it"
        elif rows is not None:
            seen = sorted({int(frames[p.frame_index[i]]) for i in rows})
            why = (f"its {len(rows)} measurement(s), from frame(s) {seen[0]}" + (f" to {seen[-1]}" if len(seen) > 1 else "")
                   + ", are too poorly conditioned to locate it")
        else:
            why = "its measurements are too poorly conditioned to locate it"
    else:
        return None
    return SolverError(f"{cfg.method}: the factor graph does not determine {what}: {why} "
                       "(gtsam: indeterminate linear system)")

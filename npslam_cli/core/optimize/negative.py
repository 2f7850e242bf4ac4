"""Negative evidence from the sensor model: what a hypothesis says the robot should have seen and did not.

With a sensor model (dataset.json `sensor`: max_range, fov_deg, p_detect; or `optimize.p_detect`) a
real object well inside a frame's view is detected with chance p_d, so a frame that had a place in
view and detected nothing near it is a miss, of chance 1 - p_d, for a real object there. Two terms of
a closure hypothesis H (`closures.score`), both in log posterior:

 (a) a tracklet that H makes a NEW object, at its place corrected by H's offset, where frames before
     its pass had that place in view and detected nothing near it: log(p_f + (1 - p_f)(1 - p_d)^n),
     p_f its label-0 (false positive) posterior, n the misses (a false positive is not missed);
 (b) a mapped object (a candidate of the group) that H leaves unassigned and that, with the pending
     frames corrected by H's offset, lies in their view while they detected nothing near it: the same
     term with the object's own label-0 posterior and n the misses in the pending frames.

H's offset is the mean object-minus-tracklet residual of its pairings (the correction of the pending
frames it implies); a hypothesis without pairings has none (the drift is unknown) and gets (a) at the
current estimate and no (b). A "shifted by one chair" closure along a row then pays for the mapped
chair at the row's end that the shifted robot should see and does not, and for the "new" chair it puts
where the earlier laps looked and saw nothing.

What the frames saw (`view.View`): only places well inside the view count (VIEW_RANGE, VIEW_FOV: the
estimate's drift moves them); a detection within NEAR of the place means the frame may have seen it; at most
MAX_UNSEEN misses count per place (misses in neighbouring frames are not independent).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from npslam_cli.core.class_model import class_posterior
from npslam_cli.core.optimize.closures import NEW, Pending
from npslam_cli.core.optimize.view import MAX_UNSEEN, NEAR, VIEW_FOV, VIEW_RANGE, View  # noqa: F401 (negative.View)

if TYPE_CHECKING:
    from npslam_cli.core.optimize.state import Look, ReplayState


def log_missed(p_false: np.ndarray | float, n: np.ndarray | int, p_detect: float) -> np.ndarray:
    """log p(n misses | a place's object): a false positive (chance p_false) is never missed."""
    p_false = np.asarray(p_false, float)
    return np.asarray(np.log(p_false + (1.0 - p_false) * (1.0 - p_detect) ** np.asarray(n, float)))


class Evidence:
    """Terms (a) and (b) of the hypotheses of one group of pending tracklets (see the module docstring)."""

    def __init__(self, rp: ReplayState, looks: list[Look], pend: list[Pending]) -> None:
        self.view, self.p_detect = rp.view(), float(rp.p.p_detect)  # type: ignore[arg-type]
        self.wm = np.array([lk.wm[:2] for lk in looks])
        self.before = [max(min(lk.frames) - rp.cfg.pass_gap, 0) for lk in looks]
        e = np.array([rp.ev[rp.tr.members[lk.t][:lk.upto]].sum(axis=0) for lk in looks])
        self.post0 = class_posterior(rp.alpha, e)[:, 0] if len(looks) else np.zeros(0)
        self.miss0 = np.array([t.miss0 for t in pend])
        self.frames = np.array(sorted(set().union(*(lk.frames for lk in looks))), dtype=np.int64)
        self.mapped = np.array(sorted({k for t in pend for k in t.cand}), dtype=np.int64)
        self.pos = np.array([rp.position(int(k))[:2] for k in self.mapped]).reshape(-1, 2)
        counts = rp.ix.counts[self.mapped] if len(self.mapped) else np.zeros((0, len(rp.alpha)))
        self.obj_post0 = class_posterior(rp.alpha, counts)[:, 0] if len(self.mapped) else np.zeros(0)
        self._new: dict[tuple[int, int, int], float] = {}

    def new_term(self, i: int, delta: np.ndarray | None) -> float:
        """(a) for pending tracklet i made a new object under offset delta (cached on a 1 cm grid)."""
        cell = np.round(delta[:2] / 0.01).astype(int) if delta is not None else np.zeros(2, int)
        key = (i, int(cell[0]), int(cell[1]))
        if key not in self._new:
            pt = self.wm[i] + (delta[:2] if delta is not None else 0.0)
            n = self.view.misses(pt[None], np.arange(self.before[i]))[0]
            self._new[key] = float(log_missed(self.post0[i], n, self.p_detect)) if n else 0.0
        return self._new[key]

    def __call__(self, choice: list[int], delta: np.ndarray | None) -> float:
        """log p(what the pending frames and the earlier ones did not see | H), less the (a) terms at the
        current estimate that the pending tracklets' new scores already hold."""
        total = 0.0
        for i, j in enumerate(choice):
            if j == NEW:
                total += self.new_term(i, delta) - float(self.miss0[i])
        if delta is None or not len(self.mapped):
            return total
        free = ~np.isin(self.mapped, [j for j in choice if j != NEW])
        if free.any():
            n = self.view.misses(self.pos[free] - delta[None, :2], self.frames)
            total += float(log_missed(self.obj_post0[free], n, self.p_detect)[n > 0].sum())
        return total

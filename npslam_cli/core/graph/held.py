"""Variables the solver had to hold: a pose or object that gtsam finds indeterminate is held by a weak prior
(HOLD_SIGMA, at most MAX_HOLDS of them) and the solve goes on; `collect_held` gathers what was held, for
the map's solver notes."""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import numpy as np

HOLD_SIGMA = 10.0  # m (and rad for a pose's heading): far weaker than any measurement, strong enough to factor


MAX_HOLDS = 8  # per graph


_INDETERMINATE = re.compile(r"Indeterminate linear system.*?\(Symbol: ([A-Za-z])(\d+)\)", re.DOTALL)


def indeterminate_variable(exc: BaseException) -> tuple[str, int] | None:
    """('x', pose) or ('l', object) that gtsam's indeterminate-system error names; None for any other error."""
    m = _INDETERMINATE.search(str(exc))
    return (m.group(1).lower(), int(m.group(2))) if m else None


@dataclass
class Held:
    """A variable a graph held with a weak prior: 'x' (pose row) or 'l' (object id of the graph), where gtsam found
    it indeterminate (`batch solve`, `marginals`, `ISAM2 update`), and the measurements of that object (rows of
    the problem, when the caller knows them)."""

    kind: str
    index: int
    where: str
    rows: np.ndarray | None = None
    remedy: str = "weak prior"  # or "QR": ISAM2 refactored with QR instead of Cholesky, nothing held


_HELD: ContextVar[list[Held] | None] = ContextVar("npslam_held", default=None)


_REMEDIES: ContextVar[bool] = ContextVar("npslam_remedies", default=True)


@contextmanager
def collect_held(remedies: bool = True) -> Iterator[list[Held]]:
    """Collect the variables held by the graphs built inside the block (`remedies` False: hold none, gtsam's
    errors propagate, for inputs that are broken as a whole and whose error the CLI explains)."""
    out: list[Held] = []
    token, token_r = _HELD.set(out), _REMEDIES.set(remedies)
    try:
        yield out
    finally:
        _HELD.reset(token)
        _REMEDIES.reset(token_r)

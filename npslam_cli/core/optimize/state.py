"""What the candidate test (`candidates`), the negative evidence (`negative`) and the duplicate test
(`duplicates`) read of association level 2's state (`replay._Replay`): its interface as a Protocol, a map
object, and a ready tracklet as the map sees it (`Look`). They live here, apart from the state itself, so that
those modules and `replay` import this one and not each other."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from npslam_cli.config import OptimizeConfig
    from npslam_cli.core.graph import IncrementalGraph
    from npslam_cli.core.optimize.object_index import ObjectIndex
    from npslam_cli.core.optimize.problem import Problem
    from npslam_cli.core.optimize.scores import Drift
    from npslam_cli.core.optimize.tracklets import Tracklets
    from npslam_cli.core.optimize.view import View


@dataclass
class MapObject:
    members: list[int] = field(default_factory=list)
    counts: np.ndarray | None = None
    frames: set[int] = field(default_factory=set)
    in_graph: bool = False
    n_tracklets: int = 0
    last: int = 0
    bound: float = 0.0  # largest eigenvalue of its absolute marginal when last refreshed (an upper bound)
    merged_into: int = -1


@dataclass
class Look:
    """A ready tracklet as the map sees it now."""

    t: int
    upto: int
    wm: np.ndarray  # world mean
    Cm: np.ndarray  # its covariance (measurement noise only)
    rf: int  # reference pose
    Jx: np.ndarray  # d(world mean)/d(reference pose tangent)
    frames: frozenset[int]
    new_score: float
    cand: list[int]
    prior: np.ndarray
    false_alone: bool  # its own label-0 posterior exceeds tau: a likely false positive
    miss0: float = 0.0  # the negative evidence (a) in new_score (`negative`)
    pruned: bool = False  # candidates were cut by the held bound alone (`candidates.held_bound`): decided jointly


class ReplayState(Protocol):
    """The state of the time-ordered pass as the tests of a tracklet read it (`replay._Replay` has it)."""

    p: Problem
    tr: Tracklets
    ev: np.ndarray
    alpha: np.ndarray
    cfg: OptimizeConfig
    log_p0: float
    d: int
    g: IncrementalGraph
    drift: Drift
    objects: list[MapObject]
    thresh: float
    negative: bool
    ix: ObjectIndex
    now: int

    def pose_matrices(self, frames: np.ndarray) -> np.ndarray: ...

    def view(self) -> View: ...

    def world(self, dets: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def shared(self, dets: np.ndarray) -> np.ndarray | None: ...

    def absorb(self, a: int, b: int) -> None: ...

    def solved(self, k: int) -> bool: ...

    def position(self, k: int) -> np.ndarray: ...

    def positions(self) -> np.ndarray: ...

    def local_variance(self, k: int) -> float: ...

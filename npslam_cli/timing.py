"""Wall time per part of a run (association, class posterior, solve, marginals, moves, I/O).

Library code marks a part with `with part("solve"): ...`; a caller that wants the figures opens
`with collect() as t:` around the work and reads `t.seconds`. Outside `collect` a part costs one
context-variable lookup. The figures go to `timing.json` beside a stage's artifacts, which no
manifest hashes: timings never make two runs of the same input differ.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from functools import wraps
from typing import ParamSpec, TypeVar

PARTS = ("read", "association", "class_posterior", "solve", "marginals", "moves", "write")


@dataclass
class Timings:
    """Seconds per part (nested parts are not double counted: the inner one's time leaves the outer)."""

    seconds: dict[str, float] = field(default_factory=dict)
    _stack: list[str] = field(default_factory=list, repr=False)

    def add(self, name: str, dt: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + dt


_CURRENT: ContextVar[Timings | None] = ContextVar("npslam_timings", default=None)


@contextmanager
def collect() -> Iterator[Timings]:
    """Collect the parts timed inside the block (nested `collect`s each get their own)."""
    t = Timings()
    token = _CURRENT.set(t)
    try:
        yield t
    finally:
        _CURRENT.reset(token)


@contextmanager
def part(name: str) -> Iterator[None]:
    """Time the block as `name` (exclusive of parts nested inside it)."""
    t = _CURRENT.get()
    if t is None:
        yield
        return
    outer = t._stack[-1] if t._stack else None
    t._stack.append(name)
    t0 = time.perf_counter()
    try:
        yield
    finally:
        dt = time.perf_counter() - t0
        t._stack.pop()
        t.add(name, dt)
        if outer is not None:
            t.add(outer, -dt)


def current_parts() -> dict[str, float]:
    """The seconds per part collected so far by the enclosing `collect` (empty outside one)."""
    t = _CURRENT.get()
    return {k: round(v, 6) for k, v in t.seconds.items()} if t is not None else {}


_P = ParamSpec("_P")
_R = TypeVar("_R")


def timed(name: str) -> Callable[[Callable[_P, _R]], Callable[_P, _R]]:
    """Decorator: every call of the function is timed as part `name`."""

    def wrap(fn: Callable[_P, _R]) -> Callable[_P, _R]:
        @wraps(fn)
        def inner(*args: _P.args, **kwargs: _P.kwargs) -> _R:
            with part(name):
                return fn(*args, **kwargs)

        return inner

    return wrap

"""The one progress callback every long step reports to (the CLI draws it as a bar; library code never prints)."""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    """`progress(step, done, total)`: `done` of `total` units of the named step are finished.

    The parameters are positional-only, so any function or lambda of three arguments fits."""

    def __call__(self, step: str, done: int, total: int, /) -> None: ...

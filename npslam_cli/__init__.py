"""npslam: object-level SLAM with a nonparametric pose graph (Mu et al., IROS 2016).

For notebooks: `import npslam_cli as npslam`, then `npslam.simulate`, `npslam.fbf_init`,
`npslam.optimize`, `npslam.report`, `npslam.load` and `npslam.save` (see `npslam_cli.api`).
They are imported on first use, so `npslam --help` stays fast.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["__version__", "fbf_init", "load", "optimize", "report", "save", "simulate"]

_API = {"simulate", "fbf_init", "optimize", "report", "load", "save"}


def __getattr__(name: str) -> Any:
    if name in _API:
        from npslam_cli import api

        return getattr(api, name)
    raise AttributeError(f"module 'npslam_cli' has no attribute {name!r}")

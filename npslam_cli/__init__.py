"""npslam: object-level SLAM with a nonparametric pose graph (Mu et al., IROS 2016).

For notebooks: `import npslam_cli as npslam`, then `npslam.simulate`, `npslam.fbf_init`,
`npslam.optimize`, `npslam.report`, `npslam.load`, `npslam.import_detections` and `npslam.save`
(see `npslam_cli.api`).
They are imported on first use, so `npslam --help` stays fast.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["__version__", "fbf_init", "import_detections", "load", "optimize", "report", "save", "simulate"]

_API = {"simulate", "import_detections", "fbf_init", "optimize", "report", "load", "save"}


def __dir__() -> list[str]:
    """The API beside the module's own names: completion in notebooks lists what `__getattr__` imports on first use."""
    return sorted(set(__all__) | {n for n in globals() if n.startswith("__")})


def __getattr__(name: str) -> Any:
    if name in _API:
        from npslam_cli import api

        return getattr(api, name)
    raise AttributeError(f"module 'npslam_cli' has no attribute {name!r}")

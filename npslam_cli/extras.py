"""Optional parts of the install (`pip install 'npslam[rgbd]'`): a stage that needs one says so in one line."""

from __future__ import annotations

import importlib.util

from npslam_cli.errors import ConfigError

# module -> the extra that installs it
EXTRAS = {"open3d": "rgbd"}


def require(module: str, what: str) -> None:
    """Raise a ConfigError naming the extra when `module` is not installed (`what`: the part that needs it)."""
    try:
        found = importlib.util.find_spec(module) is not None
    except ValueError:  # in sys.modules as None: imports of it are blocked
        found = False
    if not found:
        extra = EXTRAS[module]
        raise ConfigError(f"{what} needs {module}, which the base install leaves out: pip install 'npslam[{extra}]' "
                          f"(or, in a checkout, pip install -e '.[{extra}]')")

"""np-graph (being rewritten)."""

from npslam_cli.optimize._old import run_np_graph

__all__ = ["run_np_graph"]

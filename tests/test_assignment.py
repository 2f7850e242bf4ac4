"""The assignment within a frame (core/assignment.py): scipy's answer, with or without its search."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import linear_sum_assignment

from npslam_cli.core.assignment import min_cost_assignment

_costs = st.tuples(st.integers(1, 6), st.integers(1, 6)).flatmap(
    lambda s: arrays(float, s, elements=st.sampled_from([0.0, 1.0, 2.5, 1e12]) | st.floats(-5, 5)))


@given(_costs)
def test_the_assignment_is_scipys(cost: np.ndarray) -> None:
    rows, cols = min_cost_assignment(cost)
    r, c = linear_sum_assignment(cost)
    assert cost[rows, cols].sum() == cost[r, c].sum()
    assert rows.tolist() == r.tolist() and cols.tolist() == c.tolist()


def test_rows_at_their_own_minima_need_no_search_and_competing_rows_get_one() -> None:
    code = ("import sys, numpy as np\nfrom npslam_cli.core.assignment import min_cost_assignment as m\n"
            "r, c = m(np.array([[1.0, 5.0, 9.0], [4.0, 0.5, 9.0]])); r2, c2 = m(np.array([[1.0, 5.0, 9.0], [4.0, 0.5, 9.0]]).T)\n"
            "print(c.tolist(), r2.tolist(), c2.tolist(), 'scipy.optimize' in sys.modules)\n"
            "r, c = m(np.array([[1.0, 2.0], [1.5, 9.0]]))\n"
            "print(c.tolist(), 'scipy.optimize' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out == ["[0, 1] [0, 1] [0, 1] False", "[1, 0] True"]

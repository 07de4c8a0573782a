"""The line search's next trial inside a bracket (`newton._kinked_zero`, `newton._minimum_bounds`)
on slopes whose zero is known by hand, and its bound on convex functions drawn at random."""

import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import evsim.mechanisms.lagrangian_mpc.newton  # noqa: F401  (the module; its name is shadowed by the function)

newton = sys.modules["evsim.mechanisms.lagrangian_mpc.newton"]


def test_a_quadratic_is_left_to_regula_falsi():
    # phi = (t - 0.3)^2 on [0, 1]: its change is a straight slope's, which regula falsi solves exactly
    assert newton._kinked_zero(0.0, -0.6, 0.09, 1.0, 1.4, 0.49) is None


def test_a_flat_slope_then_a_steep_one_is_solved_exactly():
    # phi' = -1 up to 0.7, then -1 + 50 (t - 0.7): zero at 0.72; phi(0) = 0, phi(1) = 1.25
    assert newton._kinked_zero(0.0, -1.0, 0.0, 1.0, 14.0, 1.25) == pytest.approx(0.72, abs=1e-12)


def test_a_steep_slope_then_a_flat_one_is_solved_exactly():
    # phi' = -1 + 10 t up to 0.4, then 3: zero at 0.1; phi(0) = 0, phi(1) = 2.2
    assert newton._kinked_zero(0.0, -1.0, 0.0, 1.0, 3.0, 2.2) == pytest.approx(0.1, abs=1e-12)


def test_an_end_that_moved_twice_sends_the_trial_at_least_to_the_middle_of_the_bounds():
    # as the flat-then-steep case: bounds [0, 1 - 1.25 / 14]
    lo_t, hi_t = newton._minimum_bounds(0.0, -1.0, 1.0, 14.0, 1.25)
    assert (lo_t, hi_t) == pytest.approx((0.0, 1.0 - 1.25 / 14.0))
    middle = 0.5 * (lo_t + hi_t)
    assert newton._kinked_zero(0.0, -1.0, 0.0, 1.0, 14.0, 1.25, toward=-1) == pytest.approx(max(0.72, middle))
    assert newton._kinked_zero(0.0, -1.0, 0.0, 1.0, 14.0, 1.25, toward=+1) == pytest.approx(min(0.72, middle))


@st.composite
def convex_lines(draw):
    """A convex piecewise-quadratic phi on [0, 1] (phi' piecewise linear and non-decreasing, jumps
    allowed) with phi'(0) < 0 < phi'(1): its knots, its slope either side of each, and its zero."""
    k = draw(st.integers(1, 6))
    knots = np.sort(np.array(draw(st.lists(st.floats(0.01, 0.99), min_size=k, max_size=k))))
    rises = np.array(draw(st.lists(st.floats(0.0, 100.0), min_size=2 * k + 1, max_size=2 * k + 1)))
    s0 = -draw(st.floats(0.01, 50.0))
    # the slope at 0, then alternately a jump at a knot and a straight rise over the next piece
    t = np.concatenate([[0.0], np.repeat(knots, 2), [1.0]])
    s = s0 + np.concatenate([[0.0], np.cumsum(rises)])
    if not s[-1] > 0:
        s[-1] += 1.0 - s[-1]
    return t, s


def _integral_and_zero(t, s):
    """phi(1) - phi(0) and the zero of phi' (linear between the points (t, s), which may repeat a t)."""
    delta = float(np.sum(0.5 * (s[1:] + s[:-1]) * np.diff(t)))
    for a in range(len(t) - 1):
        if s[a] <= 0 <= s[a + 1]:
            if s[a + 1] == s[a] or t[a + 1] == t[a]:
                return delta, t[a]
            return delta, t[a] + (t[a + 1] - t[a]) * (-s[a]) / (s[a + 1] - s[a])
    raise AssertionError("no zero")


@settings(max_examples=300, deadline=None)
@given(convex_lines())
def test_the_minimum_of_a_convex_line_lies_within_the_bounds(line):
    t, s = line
    delta, zero = _integral_and_zero(t, s)
    lo_t, hi_t = newton._minimum_bounds(0.0, float(s[0]), 1.0, float(s[-1]), delta)
    assert lo_t - 1e-9 <= zero <= hi_t + 1e-9
    trial = newton._kinked_zero(0.0, float(s[0]), 0.0, 1.0, float(s[-1]), delta)
    assert trial is None or 0.0 <= trial <= 1.0

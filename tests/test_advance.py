"""Substep counts, time from integer counters, and failed steps that leave the state alone."""

import math

import numpy as np
import pytest

from integrator import Decay, ExplicitEuler, LinearizedImplicitEuler, StepFailure, advance, simulate, substep_count


@pytest.mark.parametrize(
    "H, h, expected",
    [
        (1.0, 0.1, 10),      # 1.0 / 0.1 = 10.000000000000002: still 10, not 11
        (0.3, 0.1, 3),       # 0.3 / 0.1 = 2.9999999999999996
        (1.0, 0.3, 4),       # ceil(3.33)
        (1e-3, 1e-4, 10),
        (0.7, 0.0, 1),       # h = 0: one step per interval
        (0.1, 0.2, 1),       # h >= H
        (0.1, 0.1, 1),
        (10.0, 1e-6, 10_000_000),
        (1.0, 1e-9, 1_000_000_000),  # 999999999.9999999: a relative tolerance would lose a substep
        (1.0, 0.1 + 1e-12, 10),
        (1.0, 0.1 - 1e-6, 11),       # h really is shorter than H / 10 (by 1e-5 of a substep)
    ],
)
def test_substep_count(H, h, expected):
    assert substep_count(H, h) == expected


@pytest.mark.parametrize("H, h", [(0.0, 0.1), (-1.0, 0.1), (math.nan, 0.1), (1.0, -0.1), (1.0, math.inf), (math.inf, 1)])
def test_substep_count_rejects_bad_intervals_naming_the_argument(H, h):
    with pytest.raises(ValueError, match="`H`|`h`"):
        substep_count(H, h)


def test_advance_takes_equal_substeps_covering_the_interval():
    # implicit Euler on x' = -k x with 4 substeps of H/4 = 0.25 (h = 0.3 asks for ceil(1/0.3) = 4)
    result = advance(Decay(k=2.0), np.array([1.0]), LinearizedImplicitEuler(), 1.0, 0.3)
    assert result.substeps == 4
    np.testing.assert_allclose(result.state, [(1 + 0.25 * 2.0) ** -4], rtol=1e-14)


def test_failed_advance_raises_and_leaves_the_input_state_untouched():
    state = np.array([1.0])
    with pytest.raises(StepFailure, match="non-finite"):
        advance(Decay(k=1e4), state, ExplicitEuler(), 10.0, 1e-2)  # h k = 100: 99**1000 overflows
    np.testing.assert_array_equal(state, [1.0])


def test_simulate_times_come_from_an_integer_counter():
    times, states = simulate(Decay(k=1.0), np.array([1.0]), ExplicitEuler(), t_end=1000.0, interval=0.1, h=0.1)
    assert len(times) == 10001 and len(states) == 10001
    np.testing.assert_array_equal(times[:-1], np.arange(10000) * 0.1)
    assert times[-1] == 1000.0


def test_too_many_stepwise_substeps_are_refused_not_attempted():
    from integrator import MassSpringSystem
    from integrator.model.builders import chain

    setup = chain(3)
    system = MassSpringSystem(setup.scene)
    with pytest.raises(StepFailure, match="needs 100000000 substeps"):
        advance(system.bind((0.0, 0.0, 0.0)), system.initial_state(setup.positions), LinearizedImplicitEuler(), 1.0, 1e-8)


def test_the_closed_form_path_takes_any_number_of_substeps():
    result = advance(Decay(k=1.0), np.array([1.0]), LinearizedImplicitEuler(), 1.0, 1e-9)
    assert result.substeps == 10**9 and result.path == "closed_form"
    # (1 + h k)^-n, written without forming 1 + 1e-9 (whose rounding alone is a 1e-7 relative error here)
    np.testing.assert_allclose(result.state, [math.exp(-(10**9) * math.log1p(1e-9))], rtol=1e-12)


class SparseLinearFirstOrder:
    """``X' = A X`` with a tridiagonal sparse ``A`` too large for the dense path."""

    order = 1

    def __init__(self, size: int):
        import scipy.sparse as sp

        self.size = size
        self.A = sp.diags([np.full(size - 1, 1.0), np.full(size, -1e4), np.full(size - 1, 2.0)], [-1, 0, 1],
                          format="csr")

    def rhs(self, X):
        return self.A @ X

    def jacobian(self, X):
        return self.A


def test_a_large_sparse_first_order_system_steps_on_a_sparse_path_and_solves_the_implicit_euler_system():
    system, h = SparseLinearFirstOrder(200), 1e-3
    X0 = np.linspace(1.0, 2.0, system.size)
    result = advance(system, X0, LinearizedImplicitEuler(), h, h)
    expected = np.linalg.solve(np.eye(system.size) - h * system.A.toarray(), X0)
    assert result.path == "banded"
    np.testing.assert_allclose(result.state, expected, rtol=1e-12)

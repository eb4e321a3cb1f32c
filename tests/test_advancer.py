"""An Advancer (a system, a method and settings kept over many intervals) is :func:`integrator.advance`, cheaper."""

from __future__ import annotations

import numpy as np
import pytest

import integrator as lib
from integrator.model.builders import chain, cloth

INTERVAL, STEP = 0.01, 1e-3
DRAG = (0.3, 0.0, -0.2)


def dragged_chain(n: int = 12):
    setup = chain(n)
    system = lib.MassSpringSystem(setup.scene)
    return system, system.initial_state(setup.positions)


#: (method, tolerance): fixed steps of a linearized, a Rosenbrock, a Newton-solved and an explicit method
#: (each compiled, kept), of a method without a kernel (the numpy path), and adaptive steps (planned each time)
SETTINGS = [(lib.LinearizedImplicitEuler(), 0.0), (lib.Rodas4(), 0.0), (lib.make_method("esdirk4"), 0.0),
            (lib.SymplecticEuler(), 0.0), (lib.NewtonImplicitEuler(), 0.0), (lib.Rodas4(), 1e-6)]


@pytest.mark.parametrize("method, tolerance", SETTINGS, ids=lambda value: getattr(value, "name", str(value)))
def test_an_advancer_reaches_the_states_advance_reaches_bit_for_bit(method, tolerance):
    system, state = dragged_chain()
    advancer = lib.Advancer(system, method, STEP, tolerance=tolerance)
    expected, proposal, expected_proposal = state, lib.StepProposal(), lib.StepProposal()
    for _ in range(4):
        result = advancer(state, DRAG, INTERVAL, proposal)
        reference = lib.advance(system.bind(DRAG), expected, method, INTERVAL, STEP, tolerance=tolerance,
                                proposal=expected_proposal)
        np.testing.assert_array_equal(result.state.x, reference.state.x)
        np.testing.assert_array_equal(result.state.v, reference.state.v)
        assert (result.substeps, result.linear_iterations, result.path, result.rejected_steps) == (
            reference.substeps, reference.linear_iterations, reference.path, reference.rejected_steps)
        state, proposal, expected, expected_proposal = result.state, result.proposal, reference.state, reference.proposal


def test_a_kept_interval_is_neither_bound_nor_planned_again(monkeypatch):
    system, state = dragged_chain()
    advancer = lib.Advancer(system, lib.LinearizedImplicitEuler(), STEP)
    first = advancer(state, DRAG, INTERVAL)

    def refused(*args, **kwargs):
        raise AssertionError("bound or planned again")

    monkeypatch.setattr(type(system), "bind", refused)
    monkeypatch.setattr(lib.stepping.execute, "plan_interval", refused)
    second = advancer(first.state, DRAG, INTERVAL)
    assert second.substeps == 10 and second.path == first.path


def test_a_kept_interval_whose_compiled_cg_breaks_down_is_stepped_on_numpy_as_advance_does():
    # compressed springs with the exact Jacobian give an indefinite matrix, on which the kernels'
    # CG breaks down: the same state advance() steps on the numpy path (CG, then SuperLU)
    setup = cloth(20)
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=False)
    method = lib.LinearizedImplicitEuler()
    advancer = lib.Advancer(system, method, 0.05)
    at_rest = system.initial_state(setup.positions)
    assert not advancer(at_rest, None, 0.1).compiled_failed  # (kept: this length's compiled interval)
    compressed = system.initial_state(setup.positions * 0.5)
    result = advancer(compressed, None, 0.1)
    reference = lib.advance(system.bind(None), compressed, method, 0.1, 0.05)
    assert result.compiled_failed and reference.compiled_failed
    np.testing.assert_array_equal(result.state.x, reference.state.x)
    assert result.path == reference.path


def test_a_kept_explicit_interval_past_the_stability_bound_is_refused_as_advance_refuses_it():
    # explicit Euler at h w = 2.2 on a stiff chain: the first interval from rest stays bounded (and
    # is kept), the stiff modes it excited then grow past the bound in a later one
    system, state = dragged_chain()
    advancer, method, no_drag = lib.Advancer(system, lib.ExplicitEuler(), 0.01), lib.ExplicitEuler(), np.zeros(3)
    taken = 0
    with pytest.raises(lib.StepFailure, match="past its stability bound") as kept:
        for taken in range(10):
            state = advancer(state, no_drag, 0.1).state
    assert taken > 0  # (refused on a kept interval, not the first)
    with pytest.raises(lib.StepFailure) as reference:
        lib.advance(system.bind(no_drag), state, method, 0.1, 0.01)
    assert str(kept.value) == str(reference.value)


def test_an_advancer_carries_cgs_memory_as_advance_does():
    setup = cloth(20)
    system = lib.MassSpringSystem(setup.scene)
    state = expected = system.initial_state(setup.positions)
    method, memory, expected_memory = lib.LinearizedImplicitEuler(), None, None
    advancer = lib.Advancer(system, method, INTERVAL)
    for _ in range(4):
        result = advancer(state, DRAG, INTERVAL, None, memory)
        reference = lib.advance(system.bind(DRAG), expected, method, INTERVAL, INTERVAL, solve_memory=expected_memory)
        assert result.path == "compiled_cg" and result.solve_memory is not None
        np.testing.assert_array_equal(result.state.x, reference.state.x)
        assert result.linear_iterations == reference.linear_iterations
        state, memory, expected, expected_memory = result.state, result.solve_memory, reference.state, reference.solve_memory

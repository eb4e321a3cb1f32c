"""A fixed implicit Euler step the guard refuses is corrected by one Newton iteration before it is halved.

The falling cloth from flat at h = 1/60 s: its first linearized step misses the springs' rotation and
creates energy (the guard refuses it); one Newton iteration of implicit Euler's own equations,
linearized where that step ended, mends it (docs/methods.md, "Never silently wrong").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import integrator as lib
from integrator.model.builders import cloth
from integrator.stepping.guard import ENERGY_GAIN_LIMIT

H = 1 / 60
DRAG = np.array([0.0, 0.0, 0.5])


def falling_cloth(width: int):
    setup = cloth(width)
    system = lib.MassSpringSystem(setup.scene)
    return setup, system, system.bind(DRAG), system.initial_state(setup.positions)


@pytest.fixture(scope="module")
def refused_and_corrected():
    """cloth:16's first step from flat: the start, the linearized step (refused), its correction, the system."""
    _, system, dynamics, start = falling_cloth(16)
    plan = lib.advance(dynamics, start, lib.LinearizedImplicitEuler(), H, H, compiled=False).plan
    configured = dynamics.configured(definite_jacobian=plan.definite_jacobian, compiled_assembly=plan.compiled_assembly)
    method = lib.LinearizedImplicitEuler()
    refused = method.step(configured, start, H, solver=plan.linear).state
    corrected, _ = method.corrected(configured, start, refused, H, plan.linear)
    return start, refused, corrected, system


def implicit_euler_residual(system, start, end) -> float:
    """``|M (v1 - v0) - h f(x1, v1)|`` on the free dofs (``x1 = x0 + h v1`` holds by construction)."""
    residual = system.mass_per_dof * (end.v - start.v) - H * system.forces(end.x, end.v, DRAG)
    return float(np.linalg.norm(residual[system.free_dofs]))


def test_the_first_step_of_the_falling_cloth_is_refused_by_the_guard(refused_and_corrected):
    start, refused, _, system = refused_and_corrected
    gain, scale = system.energy_balance(start, refused, DRAG)
    assert gain > ENERGY_GAIN_LIMIT * scale


def test_the_correction_brings_the_step_ten_times_closer_to_implicit_eulers_equations(refused_and_corrected):
    start, refused, corrected, system = refused_and_corrected
    residual = implicit_euler_residual(system, start, corrected)
    assert residual < 0.1 * implicit_euler_residual(system, start, refused)


def test_a_correction_solved_to_the_newton_forcing_is_as_close_to_implicit_eulers_equations_as_an_exact_one():
    """The correction's CG stops at ``NEWTON_FORCING`` of its right-hand side: the quadratic term dominates what is
    left (an inexact Newton step), so the corrected step is as good as one solved exactly."""
    from integrator.linalg.factorizations import NEWTON_FORCING

    _, system, dynamics, start = falling_cloth(16)
    configured = dynamics.configured(definite_jacobian=True, compiled_assembly=False)
    method = lib.LinearizedImplicitEuler()
    refused = method.step(configured, start, H, solver=lib.DirectSolver()).state
    residuals = [implicit_euler_residual(system, start, method.corrected(configured, start, refused, H, solver)[0])
                 for solver in (lib.DirectSolver(), lib.ConjugateGradient(rtol=NEWTON_FORCING))]
    assert residuals[1] <= 1.1 * residuals[0] < 0.1 * implicit_euler_residual(system, start, refused)


def test_the_corrected_step_creates_no_energy(refused_and_corrected):
    start, _, corrected, system = refused_and_corrected
    gain, _ = system.energy_balance(start, corrected, DRAG)
    assert gain <= 0.0


def test_a_refused_step_is_corrected_instead_of_halved(monkeypatch):
    _, _, dynamics, start = falling_cloth(16)
    steps = []
    step = lib.LinearizedImplicitEuler.step
    monkeypatch.setattr(lib.LinearizedImplicitEuler, "step", lambda self, *a, **k: steps.append(a[2]) or step(self, *a, **k))
    result = lib.advance(dynamics, start, lib.LinearizedImplicitEuler(), H, H, compiled=False)
    assert result.rejected_steps == 1 and steps == [H]


def test_a_step_whose_correction_is_refused_too_is_halved(monkeypatch):
    _, _, dynamics, start = falling_cloth(16)
    steps = []
    step = lib.LinearizedImplicitEuler.step
    monkeypatch.setattr(lib.LinearizedImplicitEuler, "step", lambda self, *a, **k: steps.append(a[2]) or step(self, *a, **k))
    # a "correction" that leaves the refused state as it was is refused as that state was
    monkeypatch.setattr(lib.LinearizedImplicitEuler, "corrected",
                        lambda self, dynamics, state, refused, h, solver: (refused, lib.StepStats()))
    result = lib.advance(dynamics, start, lib.LinearizedImplicitEuler(), H, H, compiled=False)
    assert steps[:2] == [H, H / 2] and result.rejected_steps >= 1


@pytest.mark.parametrize("width, path", [(16, "compiled_banded"), (20, "compiled_cg")])
def test_the_kernel_corrects_a_refused_step_as_the_numpy_path(width, path):
    _, _, dynamics, start = falling_cloth(width)
    states = {}
    for compiled in (True, False):
        state, memory = start, None
        for step in range(3):
            result = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), H, H, solve_memory=memory,
                                 compiled=compiled)
            state, memory = result.state, result.solve_memory
            assert result.path == path or not compiled
            assert result.rejected_steps == (1 if step == 0 else 0)
        states[compiled] = state
    np.testing.assert_allclose(states[True].x, states[False].x, rtol=0, atol=1e-7)
    np.testing.assert_allclose(states[True].v, states[False].v, rtol=0, atol=1e-6)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
def test_after_a_corrected_step_cgs_memory_holds_the_corrected_velocity_change(compiled):
    _, system, dynamics, start = falling_cloth(20)
    result = lib.advance(dynamics, start, lib.LinearizedImplicitEuler(), H, H, compiled=compiled)
    assert result.rejected_steps == 1 and result.solve_memory.taus == (H,)
    change = (result.state.v - start.v)[system.free_dofs]
    np.testing.assert_allclose(result.solve_memory.solutions[-1], change, rtol=0, atol=1e-12 * np.abs(change).max())


def test_the_corrected_steps_are_first_order_accurate_on_the_handle():
    """Four steps with the first corrected: the handle's error against implicit Euler at h / 16 is at most
    twice that of steps of h / 2 (a first-order method's error halves with the step)."""
    setup, _, dynamics, start = falling_cloth(16)
    handle = 3 * setup.scene.handle + np.arange(3)

    def handle_after(h):
        state = start
        for _ in range(4):
            state = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), H, h, max_work=math.inf).state
        return state.x[handle]

    reference = handle_after(H / 16)
    assert np.linalg.norm(handle_after(H) - reference) <= 2.0 * np.linalg.norm(handle_after(H / 2) - reference)

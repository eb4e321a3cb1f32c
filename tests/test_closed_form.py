"""The closed-form path for decoupled linear dynamics equals stepping substep by substep."""

from __future__ import annotations

import numpy as np
import pytest

import integrator as lib
from integrator.methods.stability import particle_rate
from integrator.stepping.closed_form import affine_power
from integrator.stepping.closed_form import PowerCache
from integrator.stepping.plan import LTI_MAX_DOFS
from integrator.model.builders import chain

#: Tolerance of the comparison: repeated squaring rounds differently from
#: stepping, by a few ulps per squaring (log2 of the substep count).
RTOL = 1e-11


def test_affine_power_is_n_applications():
    matrix, offset = ((0.9, 0.1), (-0.2, 0.95)), (0.3, -0.1)
    z = np.array([1.0, 2.0])
    stepped = z.copy()
    for _ in range(37):
        stepped = np.array(matrix) @ stepped + np.array(offset)
    power, accumulated = affine_power(matrix, offset, 37)
    np.testing.assert_allclose(np.array(power) @ z + np.array(accumulated), stepped, rtol=1e-13)


#: Every one-step method: the closed form is derived from each one's linear map.
SECOND_ORDER = [name for name, cls in lib.METHODS.items() if cls.linear_map_available]
FIRST_ORDER = [name for name in SECOND_ORDER if 1 in lib.METHODS[name].systems]


FIRST_ORDER_CASES = [(1e3, 1e-4, 0.01), (1.0, 0.1, 1.0), (1e6, 1e-2, 1.0), (0.0, 1e-3, 0.05), (40.0, 0.0, 0.3)]


@pytest.mark.parametrize("method, k, h, H", [
    (method, *case) for method in FIRST_ORDER for case in FIRST_ORDER_CASES
    # an explicit method past its stability bound diverges, and is refused; that is tested on its own
    if not (case[1] or case[2]) * case[0] > lib.make_method(method).stable_step_limit(1, 1.0)
])
def test_first_order_closed_form_equals_stepping(method, k, h, H):
    dynamics = lib.ParticleOnLineFirstOrder(k=k, fx=2.0, fy=-3.0)
    X0 = np.array([0.5, 0.25])
    fast = lib.advance(dynamics, X0, lib.make_method(method), H, h)
    slow = lib.advance(dynamics, X0, lib.make_method(method), H, h, stepwise=True)
    assert fast.path == "closed_form" and slow.path != "closed_form" and fast.substeps == slow.substeps
    np.testing.assert_allclose(fast.state, slow.state, rtol=RTOL, atol=1e-15)


SECOND_ORDER_CASES = [(400.0, 1.0, 0.0, 1e-3, 0.05), (1e4, 2.0, 3.0, 1e-3, 0.1), (0.0, 1.0, 0.5, 1e-2, 0.2),
                      (25.0, 0.5, 0.0, 0.0, 0.01)]


def within_stability(method, k, m, c, step):
    """Whether an explicit ``method`` is stable on the oscillator ``m y'' = -k y - c v`` at ``step``
    (past its bound it grows the oscillation, and is refused: tested on its own)."""
    rate, damping_ratio, _ = particle_rate(2, k, m, c)
    return step <= lib.make_method(method).stable_step_limit(2, rate, damping_ratio)


@pytest.mark.parametrize("method, k, m, c, h, H", [(method, *case) for method in SECOND_ORDER
                                                   for case in SECOND_ORDER_CASES
                                                   if within_stability(method, *case[:3], case[3] or case[4])])
def test_second_order_closed_form_equals_stepping(method, k, m, c, h, H):
    system = lib.MassSpringSystem(lib.particle_on_line_scene(k=k, m=m, c=c))
    state = lib.SecondOrderState(np.array([0.1, 0.3]), np.array([-0.5, 1.0]))
    dynamics = system.bind((1.5, -2.0))
    fast = lib.advance(dynamics, state, lib.make_method(method), H, h)
    slow = lib.advance(dynamics, state, lib.make_method(method), H, h, stepwise=True)
    assert fast.path == "closed_form"
    np.testing.assert_allclose(fast.state.x, slow.state.x, rtol=RTOL, atol=1e-14)
    np.testing.assert_allclose(fast.state.v, slow.state.v, rtol=RTOL, atol=1e-14)


def test_a_thousand_substeps_in_closed_form_match_stepping():
    dynamics = lib.ParticleOnLineFirstOrder(k=1e3, fy=10.0)
    fast = lib.advance(dynamics, np.array([0.0, 1.0]), lib.LinearizedImplicitEuler(), 1.0, 1e-3)
    slow = lib.advance(dynamics, np.array([0.0, 1.0]), lib.LinearizedImplicitEuler(), 1.0, 1e-3, stepwise=True)
    assert fast.substeps == 1000
    np.testing.assert_allclose(fast.state, slow.state, rtol=RTOL)


def test_coupled_scenes_take_the_stepwise_path():
    positions = np.array([[0.0, 0.0], [1.2, 0.0]])
    scene = lib.Scene(mass=np.ones(2), pinned=np.array([True, False]), dim=2,
                      springs=lib.Springs.create([[0, 1]], 10.0, 1.0), handle=1)
    system = lib.MassSpringSystem(scene)
    state = system.initial_state(positions)
    result = lib.advance(system.bind((0.0, 1.0)), state, lib.LinearizedImplicitEuler(), 0.1, 0.01)
    in_python = lib.advance(system.bind((0.0, 1.0)), state, lib.LinearizedImplicitEuler(), 0.1, 0.01, compiled=False)
    assert (result.path, in_python.path) == ("compiled_dense", "dense")


def test_a_slanted_penalty_line_couples_the_axes_into_the_matrix_power():
    scene = lib.Scene(mass=np.ones(1), pinned=np.array([False]), dim=2, handle=0,
                      penalty_lines=lib.PenaltyLines.create([0], [[0.0, 0.0]], [[1.0, 1.0]], [100.0]))
    system = lib.MassSpringSystem(scene)
    state = system.initial_state([[0.0, 1.0]])
    fast = lib.advance(system.bind((0.0, 1.0)), state, lib.LinearizedImplicitEuler(), 0.1, 1e-4)
    slow = lib.advance(system.bind((0.0, 1.0)), state, lib.LinearizedImplicitEuler(), 0.1, 1e-4, stepwise=True)
    assert (fast.path, slow.path) == ("lti_power", "compiled_dense")
    np.testing.assert_allclose(fast.state.x, slow.state.x, rtol=1e-12, atol=1e-14)


def test_closed_form_reports_an_explicit_blow_up():
    with pytest.raises(lib.StepFailure, match="non-finite"):
        lib.advance(lib.Decay(k=1e4), np.array([1.0]), lib.ExplicitEuler(), 10.0, 1e-2)


def small_linear_chain(n=6):
    setup = chain(n, stiffness=300.0, total_mass=0.2 * n, rest_length=0.0, linear_damping=0.1)
    system = lib.MassSpringSystem(setup.scene)
    return system, system.initial_state(setup.positions, np.full((n, 3), 0.05))


@pytest.mark.parametrize("method", SECOND_ORDER)
def test_small_linear_coupled_scene_takes_the_matrix_power_and_equals_stepping(method):
    system, state = small_linear_chain()
    dynamics = system.bind((0.4, -0.2, 1.0))
    fast = lib.advance(dynamics, state, lib.make_method(method), 0.1, 1e-4)
    slow = lib.advance(dynamics, state, lib.make_method(method), 0.1, 1e-4, stepwise=True)
    assert fast.path == "lti_power" and fast.substeps == 1000
    np.testing.assert_allclose(fast.state.x, slow.state.x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fast.state.v, slow.state.v, rtol=1e-10, atol=1e-11)


def test_matrix_power_is_reused_for_a_new_input():
    system, state = small_linear_chain()
    stepper = lib.LinearizedImplicitEuler()
    lib.advance(system.bind((0.0, 0.0, 0.0)), state, stepper, 0.1, 1e-4)
    assert len(system.derived(PowerCache).affine_powers) == 1
    fast = lib.advance(system.bind((1.0, 2.0, 3.0)), state, stepper, 0.1, 1e-4)
    slow = lib.advance(system.bind((1.0, 2.0, 3.0)), state, stepper, 0.1, 1e-4, stepwise=True)
    assert len(system.derived(PowerCache).affine_powers) == 1
    np.testing.assert_allclose(fast.state.x, slow.state.x, rtol=1e-10, atol=1e-12)


def test_cg_policies_of_different_tolerances_each_get_their_own_matrix_power():
    # the map is measured by stepping with the policy's solves: a looser CG measures another map,
    # and must get the one a fresh system measures for it, not the tighter policy's
    tight, loose = lib.ConjugateGradient(rtol=1e-12), lib.ConjugateGradient(rtol=1e-2)
    stepper, drag = lib.LinearizedImplicitEuler(), (0.4, -0.2, 1.0)
    system, state = small_linear_chain()
    after_tight = lib.advance(system.bind(drag), state, stepper, 0.1, 1e-4, solver=tight)
    after_loose = lib.advance(system.bind(drag), state, stepper, 0.1, 1e-4, solver=loose)
    fresh_system, _ = small_linear_chain()
    fresh = lib.advance(fresh_system.bind(drag), state, stepper, 0.1, 1e-4, solver=loose)
    assert after_tight.path == after_loose.path == fresh.path == "lti_power"
    np.testing.assert_array_equal(after_loose.state.x, fresh.state.x)
    assert len(system.derived(PowerCache).affine_powers) == 2


def test_a_small_linear_scene_with_few_substeps_steps_compiled_and_takes_the_power_on_numpy():
    system, state = small_linear_chain()
    dynamics, stepper = system.bind((0.4, -0.2, 1.0)), lib.LinearizedImplicitEuler()
    compiled = lib.advance(dynamics, state, stepper, 0.05, 1e-3)   # 50 substeps: a compiled substep beats the build
    on_numpy = lib.advance(dynamics, state, stepper, 0.05, 1e-3, compiled=False)  # a numpy substep does not
    assert (compiled.path, on_numpy.path) == ("compiled_block_tridiagonal", "lti_power")
    np.testing.assert_allclose(compiled.state.x, on_numpy.state.x, rtol=1e-10, atol=1e-12)


def test_nonlinear_scenes_do_not_take_the_matrix_power():
    system = lib.MassSpringSystem(lib.model.builders.chain(4).scene)
    result = lib.advance(system.bind((0.0, 0.0, 0.0)), system.initial_state(lib.model.builders.chain(4).positions),
                         lib.LinearizedImplicitEuler(), 0.01, 1e-3)
    assert result.path == "compiled_block_tridiagonal"


def test_a_mid_size_linear_scene_takes_the_matrix_power_from_its_second_interval_with_many_substeps():
    system, state = small_linear_chain(n=40)  # 120 dofs: above the small-scene limit
    assert system.ndof > LTI_MAX_DOFS
    dynamics = system.bind((0.4, -0.2, 1.0))
    stepper = lib.LinearizedImplicitEuler()
    first = lib.advance(dynamics, state, stepper, 0.1, 1e-4)     # 1000 substeps: stepped, the (dt, n) remembered
    second = lib.advance(dynamics, state, stepper, 0.1, 1e-4)    # the same interval again: the power
    few = lib.advance(dynamics, state, stepper, 0.01, 1e-4)      # 100 substeps: compiled stepping is cheaper
    assert (first.path, second.path, few.path) == ("compiled_block_tridiagonal", "lti_power", "compiled_block_tridiagonal")
    np.testing.assert_allclose(second.state.x, first.state.x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(second.state.v, first.state.v, rtol=1e-10, atol=1e-11)

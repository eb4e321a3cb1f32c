"""Second-order stiff steppers (trapezoidal, SDIRK2, BDF2) and adaptive stepping: orders, exact discrete solutions, stability."""

from __future__ import annotations

import math

import numpy as np
import pytest

from helpers import fitted_order, reference_second_order
from integrator import (
    ADAPTIVE_METHODS,
    BDF2,
    SDIRK2,
    Decay,
    MassSpringSystem,
    ParticleOnLineFirstOrder,
    SecondOrderState,
    StepFailure,
    Trapezoidal,
    advance,
    load_scene,
    make_stepper,
    particle_on_line_scene,
    simulate,
)
from integrator.scenes import chain
from integrator.steppers import _implicit_second_order_map
from integrator.stiff_steppers import SDIRK2_GAMMA, _linear_map_2x2

IMPLICIT_METHODS = ["implicit_euler", "implicit_euler_newton", "trapezoidal", "sdirk2", "bdf2"]
SECOND_ORDER_METHODS = ["trapezoidal", "sdirk2", "bdf2"]


def sdirk2_stability(z: float) -> float:
    g = SDIRK2_GAMMA
    return (1.0 + (1.0 - 2.0 * g) * z) / (1.0 - g * z) ** 2


# -- convergence orders ---------------------------------------------------------

@pytest.mark.parametrize("method", ["implicit_euler", "explicit_euler", *SECOND_ORDER_METHODS])
def test_fitted_order_on_decay_matches_the_stated_order(method):
    stepper = make_stepper(method)
    steps = [1 / 50, 1 / 100, 1 / 200, 1 / 400]
    errors = [abs(advance(Decay(3.0), np.array([1.0]), stepper, 1.0, h, closed_form=False).state[0] - math.exp(-3.0))
              for h in steps]
    assert fitted_order(steps, errors) == pytest.approx(stepper.order, abs=0.05)


@pytest.mark.parametrize("method", ["implicit_euler", *SECOND_ORDER_METHODS])
def test_fitted_order_on_the_nonlinear_hanging_chain_matches_the_stated_order(method):
    # rest-length springs, gravity and a dragging force: nonlinear, so this checks
    # that the linearized stages keep their order (exact Jacobians)
    setup = load_scene("chain:5")
    system = MassSpringSystem(setup.scene)
    dynamics = system.bind(np.array([1.0, 0.0, 0.0]))
    state = system.initial_state(setup.positions, setup.velocities)
    t_end = 0.2
    reference = reference_second_order(dynamics, state, t_end)[:state.x.size]
    stepper = make_stepper(method)
    steps = [t_end / n for n in (200, 400, 800, 1600)]
    errors = [np.max(np.abs(advance(dynamics, state, stepper, t_end, h, closed_form=False).state.x - reference))
              for h in steps]
    assert fitted_order(steps, errors) == pytest.approx(stepper.order, abs=0.1)


# -- exact discrete solutions ---------------------------------------------------

@pytest.mark.parametrize("hk", [1e-3, 0.5, 3.0, 1e4, 1e8])
def test_sdirk2_step_on_decay_is_its_stability_function(hk):
    x1 = SDIRK2().step(Decay(1.0), np.array([1.0]), hk)[0][0]
    # absolute round-off of the increment form y0 + h (...) at |y0| = 1
    assert x1 == pytest.approx(sdirk2_stability(-hk), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("hk", [1e-3, 0.5, 3.0, 1e4, 1e8])
def test_trapezoidal_step_on_decay_is_its_stability_function(hk):
    x1 = Trapezoidal().step(Decay(1.0), np.array([1.0]), hk)[0][0]
    assert x1 == pytest.approx((1.0 - hk / 2) / (1.0 + hk / 2), rel=1e-12)


@pytest.mark.parametrize("hk", [0.1, 2.0, 1e6])
def test_bdf2_on_decay_follows_the_bdf2_recurrence_after_an_sdirk2_start(hk):
    n = 12
    result = advance(Decay(1.0), np.array([1.0]), BDF2(), n * hk, hk, closed_form=False)
    x_prev, x = 1.0, sdirk2_stability(-hk)
    for _ in range(n - 1):  # (3/2 + z) x_{n+1} = 2 x_n - x_{n-1}/2, z = h k
        x_prev, x = x, (2.0 * x - 0.5 * x_prev) / (1.5 + hk)
    assert result.state[0] == pytest.approx(x, rel=1e-10, abs=1e-300)


def test_the_generic_two_by_two_map_reproduces_implicit_eulers():
    for h, kappa, gamma, m in [(0.1, -100.0, -0.5, 2.0), (1e-4, -1e6, 0.0, 1.0), (3.0, 0.0, -2.0, 0.5)]:
        S, e = _linear_map_2x2(h, kappa, gamma, m, h, 0.0)
        S_ref, e_ref = _implicit_second_order_map(h, kappa, gamma, m)
        np.testing.assert_allclose(np.array(S), np.array(S_ref), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(e, e_ref, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("method", ["trapezoidal", "sdirk2"])
@pytest.mark.parametrize("order", [1, 2])
def test_closed_form_equals_stepping_substep_by_substep(method, order):
    stepper = make_stepper(method)
    if order == 1:
        dynamics, state = ParticleOnLineFirstOrder(1e4, 2.0, 30.0), np.array([0.3, 1.0])
    else:
        dynamics = MassSpringSystem(particle_on_line_scene(k=1e4, m=2.0, c=3.0)).bind((2.0, 30.0))
        state = SecondOrderState(np.array([0.3, 1.0]), np.array([0.5, -2.0]))
    jumped = advance(dynamics, state, stepper, 0.37, 1e-3)
    stepped = advance(dynamics, state, stepper, 0.37, 1e-3, closed_form=False)
    assert jumped.path == "closed_form" and stepped.path != "closed_form"
    for a, b in zip(np.atleast_2d(getattr(jumped.state, "x", jumped.state)), np.atleast_2d(getattr(stepped.state, "x", stepped.state))):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)


def test_bdf2_does_not_take_the_one_step_closed_form():
    dynamics = ParticleOnLineFirstOrder(10.0, 0.0, 1.0)
    result = advance(dynamics, np.array([0.0, 1.0]), BDF2(), 1.0, 0.01)
    assert result.path != "closed_form" and result.substeps == 100


@pytest.mark.parametrize("method", SECOND_ORDER_METHODS)
def test_linear_coupled_scene_power_equals_stepping(method):
    # a small linear scene (zero rest length springs): the lti_power path for one-step methods
    setup = chain(4, stiffness=50.0, rest_length=0.0)
    system = MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    stepper = make_stepper(method)
    dynamics = system.bind(np.array([0.5, 0.0, 0.0]))
    fast = advance(dynamics, state, stepper, 0.5, 1e-3)
    slow = advance(dynamics, state, stepper, 0.5, 1e-3, closed_form=False)
    assert fast.path == ("lti_power" if method != "bdf2" else slow.path)
    np.testing.assert_allclose(fast.state.x, slow.state.x, rtol=1e-9, atol=1e-12)


# -- stability --------------------------------------------------------------------

@pytest.mark.parametrize("method", IMPLICIT_METHODS)
@pytest.mark.parametrize("hk", [1e-3, 1.0, 1e2, 1e4, 1e6, 1e8])
def test_implicit_methods_never_grow_on_decay(method, hk):
    result = advance(Decay(1.0), np.array([1.0]), make_stepper(method), 50 * hk, hk, closed_form=False)
    assert np.isfinite(result.state[0]) and abs(result.state[0]) <= 1.0


@pytest.mark.parametrize("method", ["implicit_euler", "sdirk2", "bdf2"])
def test_l_stable_methods_damp_the_stiffest_component_at_once(method):
    # h k = 1e8: after two steps an L-stable method has all but removed the transient
    result = advance(Decay(1.0), np.array([1.0]), make_stepper(method), 2e8, 1e8, closed_form=False)
    assert abs(result.state[0]) < 1e-7


def test_trapezoidal_rings_on_the_stiffest_component():
    # A-stable but not L-stable: R(-inf) = -1, the documented weakness
    result = advance(Decay(1.0), np.array([1.0]), Trapezoidal(), 1e8, 1e8, closed_form=False)
    assert result.state[0] == pytest.approx(-1.0, abs=1e-7)


@pytest.mark.parametrize("hw", [1e-2, 1.0, 1e2, 1e4])
def test_trapezoidal_keeps_the_energy_of_an_undamped_oscillator(hw):
    system = MassSpringSystem(particle_on_line_scene(k=1e4, m=1.0, c=0.0))
    h = hw / 100.0
    state = SecondOrderState(np.array([0.0, 1.0]), np.array([0.0, 3.0]))
    result = advance(system.bind((0.0, 0.0)), state, Trapezoidal(), 200 * h, h, closed_form=False)
    energy = sum(system.energy(state)), sum(system.energy(result.state))
    assert energy[1] == pytest.approx(energy[0], rel=1e-11)


# -- adaptive stepping ------------------------------------------------------------

def test_adaptive_methods_are_implicit_euler_and_sdirk2():
    assert set(ADAPTIVE_METHODS) == {"implicit_euler", "sdirk2"}


@pytest.mark.parametrize("method", ["implicit_euler", "sdirk2"])
@pytest.mark.parametrize("tolerance", [1e-3, 1e-5])
def test_adaptive_global_error_on_decay_is_within_a_small_multiple_of_tolerance_to_the_order_over_two(method, tolerance):
    # The controller holds the local error of a first-order companion, ~h^2, to tol:
    # h ~ tol^(1/2), so a method of order p ends with a global error ~ tol^(p/2).
    stepper = make_stepper(method)
    result = advance(Decay(5.0), np.array([1.0]), stepper, 1.0, 0.0, tolerance=tolerance)
    assert abs(result.state[0] - math.exp(-5.0)) < 10 * tolerance ** (stepper.order / 2)


@pytest.mark.parametrize("method", ["implicit_euler", "sdirk2"])
def test_adaptive_global_error_scales_as_tolerance_to_the_order_over_two(method):
    stepper = make_stepper(method)
    tolerances = [1e-4, 1e-5, 1e-6, 1e-7]
    errors = [abs(advance(Decay(5.0), np.array([1.0]), stepper, 1.0, 0.0, tolerance=tol).state[0] - math.exp(-5.0))
              for tol in tolerances]
    assert fitted_order(tolerances, errors) == pytest.approx(stepper.order / 2, abs=0.1)


@pytest.mark.parametrize("method", ["implicit_euler", "sdirk2"])
def test_adaptive_steps_never_exceed_h_and_end_exactly_at_the_interval(method):
    taken = []
    stepper = make_stepper(method)
    original = stepper.step_with_error

    def recording(dynamics, state, h):
        taken.append(h)
        return original(dynamics, state, h)

    stepper.step_with_error = recording
    result = advance(ParticleOnLineFirstOrder(1e3, 1.0, 5.0), np.array([0.0, 1.0]), stepper, 0.7, 0.05, tolerance=1e-4)
    assert max(taken) <= 0.05 and result.substeps + result.rejected_steps == len(taken)
    # x' = fx = 1 is integrated exactly: x(end) is the sum of the accepted steps
    assert result.state[0] == pytest.approx(0.7, rel=1e-14)


@pytest.mark.parametrize("method", ["implicit_euler", "sdirk2"])
def test_adaptive_stiff_particle_is_not_held_to_the_explicit_stability_limit(method):
    # k = 1e6: explicit stepping needs h < 2e-6, i.e. 500 000 steps for one second
    dynamics = ParticleOnLineFirstOrder(1e6, 1.0, 1000.0)
    X0 = np.array([0.0, 1.0])
    result = advance(dynamics, X0, make_stepper(method), 1.0, 0.0, tolerance=1e-3)
    assert result.substeps < 500
    np.testing.assert_allclose(result.state, dynamics.exact(X0, 1.0), atol=1e-5)


def test_adaptive_simulation_carries_the_proposed_step_between_intervals():
    times, states = simulate(Decay(5.0), np.array([1.0]), SDIRK2(), t_end=1.0, interval=0.1, h=0.0, tolerance=1e-6)
    np.testing.assert_allclose([s[0] for s in states], np.exp(-5.0 * times), atol=1e-5)


@pytest.mark.parametrize("method", ["trapezoidal", "bdf2", "explicit_euler", "implicit_euler_newton"])
def test_adaptive_stepping_is_refused_for_methods_without_an_error_estimate(method):
    with pytest.raises(StepFailure, match=f"method '{method}' has no error estimate"):
        advance(Decay(1.0), np.array([1.0]), make_stepper(method), 1.0, 0.1, tolerance=1e-3)


@pytest.mark.parametrize("tolerance", [-1e-3, math.nan, math.inf])
def test_bad_tolerance_is_refused_with_its_value(tolerance):
    with pytest.raises(ValueError, match="tolerance"):
        advance(Decay(1.0), np.array([1.0]), SDIRK2(), 1.0, 0.1, tolerance=tolerance)


def test_an_unreachable_tolerance_fails_loudly_and_leaves_the_state():
    state = np.array([1.0])
    with pytest.raises(StepFailure, match="cannot be met"):
        advance(Decay(1.0), state, SDIRK2(), 1.0, 0.1, tolerance=1e-300)
    assert state[0] == 1.0


@pytest.mark.parametrize("method", ["implicit_euler", "sdirk2"])
def test_adaptive_second_order_chain_is_accurate(method):
    setup = load_scene("chain:5")
    system = MassSpringSystem(setup.scene)
    dynamics = system.bind(np.array([1.0, 0.0, 0.0]))
    state = system.initial_state(setup.positions, setup.velocities)
    reference = reference_second_order(dynamics, state, 0.2)
    result = advance(dynamics, state, make_stepper(method), 0.2, 0.0, tolerance=1e-6)
    assert np.max(np.abs(result.state.x - reference[:state.x.size])) < 1e-4

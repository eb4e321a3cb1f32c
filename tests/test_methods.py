"""The linearly implicit family: fitted orders, stability functions, exact discrete solutions, the step
contract, adaptive control, and the extrapolated Euler's tableau, order control and large steps."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from integrator import (
    ADAPTIVE_METHODS,
    BDF2,
    METHODS,
    SDIRK2,
    Decay,
    ErrorNorm,
    ExtrapolatedEuler,
    MassSpringSystem,
    ParticleOnLineFirstOrder,
    PIController,
    SecondOrderState,
    StepFailure,
    StepProposal,
    Trapezoidal,
    advance,
    load_scene,
    make_method,
    particle_on_line_scene,
    simulate,
)
from integrator.methods.extrapolation import FIRST_COLUMN, MAX_ORDER
from integrator.methods.sdirk2 import SDIRK2_GAMMA
from integrator.model.builders import chain
from tests.helpers import fitted_order, reference_second_order

FIRST_ORDER_METHODS = [name for name, cls in METHODS.items() if 1 in cls.systems]
IMPLICIT_METHODS = [name for name, cls in METHODS.items() if not cls.explicit]
#: One-step methods whose linear map (and so stability function) is derived from their stages.
LINEAR_MAP_METHODS = [name for name in FIRST_ORDER_METHODS if METHODS[name].linear_map_available]
L_STABLE = [name for name in LINEAR_MAP_METHODS if make_method(name).l_stable]
A_STABLE = [name for name in LINEAR_MAP_METHODS if make_method(name).a_stable and not make_method(name).explicit]


def nonlinear_chain():
    """Three masses on rest-length springs, dragged sideways: a smooth nonlinear motion."""
    setup = chain(3, stiffness=30.0)
    system = MassSpringSystem(setup.scene)
    return system.bind(np.array([1.0, 0.0, 0.0])), system.initial_state(setup.positions, setup.velocities)


# -- convergence orders ---------------------------------------------------------------

@pytest.mark.parametrize("method", FIRST_ORDER_METHODS)
def test_fitted_order_on_decay_matches_the_stated_order(method):
    scheme = make_method(method)
    steps = [1 / 50, 1 / 100, 1 / 200, 1 / 400]
    errors = [abs(advance(Decay(3.0), np.array([1.0]), scheme, 1.0, h, stepwise=True).state[0] - math.exp(-3.0))
              for h in steps]
    assert fitted_order(steps, errors) == pytest.approx(scheme.order, abs=0.06)


@pytest.mark.parametrize("method", IMPLICIT_METHODS)
def test_fitted_order_on_the_nonlinear_chain_matches_the_stated_order(method):
    # rest-length springs, gravity and a dragging force: nonlinear, so this checks that
    # the linearized stages keep their order (exact Jacobians, frozen per step)
    dynamics, state = nonlinear_chain()
    t_end = 0.5
    reference = reference_second_order(dynamics, state, t_end)[:state.x.size]
    scheme = make_method(method)
    steps = [t_end / n for n in (100, 200, 400, 800)]
    errors = [np.max(np.abs(advance(dynamics, state, scheme, t_end, h, stepwise=True).state.x - reference))
              for h in steps]
    assert fitted_order(steps, errors) == pytest.approx(scheme.order, abs=0.1)


#: Step counts over t = 0.5 where each fixed order is in its asymptotic range on
#: the nonlinear chain and above the reference's round-off (found by a sweep).
EXTRAPOLATION_WINDOWS = {1: (200, 400, 800, 1600), 2: (64, 128, 256, 512), 3: (32, 64, 128, 256),
                         4: (24, 48, 96, 192), 5: (16, 32, 64)}


@pytest.mark.parametrize("order", sorted(EXTRAPOLATION_WINDOWS))
def test_extrapolated_euler_has_its_fixed_order_on_the_nonlinear_chain(order):
    dynamics, state = nonlinear_chain()
    t_end = 0.5
    reference = reference_second_order(dynamics, state, t_end)[:state.x.size]
    steps = [t_end / n for n in EXTRAPOLATION_WINDOWS[order]]
    errors = [np.max(np.abs(advance(dynamics, state, ExtrapolatedEuler(order), t_end, h, stepwise=True).state.x
                            - reference)) for h in steps]
    assert fitted_order(steps, errors) == pytest.approx(order, abs=0.25)


def exp_exact(z: Fraction, terms: int = 60) -> Fraction:
    """``exp(z)`` for a small rational ``z``, to far below any error here (Taylor series)."""
    total, term = Fraction(0), Fraction(1)
    for k in range(1, terms):
        total += term
        term = term * z / k
    return total


@pytest.mark.parametrize("order", range(1, MAX_ORDER + 1))
def test_extrapolated_euler_local_error_has_order_plus_one_in_exact_arithmetic(order):
    # In double precision orders above ~5 vanish below round-off before they show
    # (the error constant of T_kk is about 1/k!^2), so the table is run in exact
    # rational arithmetic on y' = lambda y: row j is (1 - z/j)^-j, z = h lambda.
    method = ExtrapolatedEuler(order)
    zs = [Fraction(-1, 2 ** i) for i in range(6, 11)]
    errors = []
    for z in zs:
        table = []
        for j in range(1, order + 1):
            table = method.extrapolate(table, (1 - z / j) ** -j, j)
        errors.append(float(abs(table[-1] - exp_exact(z))))
    assert fitted_order([float(-z) for z in zs], errors) == pytest.approx(order + 1, abs=0.1)


# -- stability ---------------------------------------------------------------------------

@pytest.mark.parametrize("method", LINEAR_MAP_METHODS)
@pytest.mark.parametrize("hk", [1e-3, 0.5, 3.0, 1e4, 1e8])
def test_a_step_on_decay_is_the_stability_function_derived_from_the_stages(method, hk):
    scheme = make_method(method)
    x1 = scheme.step(Decay(1.0), np.array([1.0]), hk).state[0]
    assert x1 == pytest.approx(scheme.stability_function(-hk).real, rel=1e-11, abs=1e-14)


@pytest.mark.parametrize("hk", [1e-3, 0.5, 3.0, 1e4, 1e8])
def test_sdirk2_stability_function_is_alexanders(hk):
    g = SDIRK2_GAMMA
    expected = (1.0 + (1.0 - 2.0 * g) * -hk) / (1.0 + g * hk) ** 2
    assert SDIRK2().stability_function(-hk).real == pytest.approx(expected, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("hk", [1e-3, 0.5, 3.0, 1e4, 1e8])
def test_trapezoidal_stability_function_is_the_pade_1_1(hk):
    assert Trapezoidal().stability_function(-hk).real == pytest.approx((1.0 - hk / 2) / (1.0 + hk / 2), rel=1e-12)


@pytest.mark.parametrize("method", L_STABLE)
def test_l_stable_methods_damp_the_stiffest_component(method):
    assert abs(make_method(method).stability_function(-1e8)) < 1e-6


@pytest.mark.parametrize("method", L_STABLE)
def test_l_stable_methods_remove_a_transient_at_h_k_1e8_in_two_steps(method):
    result = advance(Decay(1.0), np.array([1.0]), make_method(method), 2e8, 1e8, stepwise=True)
    assert abs(result.state[0]) < 1e-7


@pytest.mark.parametrize("method", A_STABLE)
def test_a_stable_methods_do_not_grow_anywhere_on_the_imaginary_axis(method):
    scheme = make_method(method)
    assert max(abs(scheme.stability_function(1j * y)) for y in np.logspace(-3, 8, 800)) <= 1.0 + 1e-12


@pytest.mark.parametrize("order, bound", [(3, 1.0017), (4, 1.0049), (6, 1.0096), (8, 1.0130)])
def test_higher_extrapolation_orders_are_a_alpha_stable_with_the_documented_growth(order, bound):
    scheme = ExtrapolatedEuler(order)
    growth = max(abs(scheme.stability_function(1j * y)) for y in np.logspace(-2, 3, 4000))
    assert 1.0 < growth <= bound
    # within 89.5 degrees of the negative real axis nothing grows
    sector = np.logspace(-3, 8, 600) * np.exp(1j * math.radians(180 - 89.5))
    assert max(abs(scheme.stability_function(z)) for z in sector) <= 1.0 + 1e-12


@pytest.mark.parametrize("method", IMPLICIT_METHODS)
@pytest.mark.parametrize("hk", [1e-3, 1.0, 1e2, 1e4, 1e6, 1e8])
def test_implicit_methods_never_grow_on_decay(method, hk):
    result = advance(Decay(1.0), np.array([1.0]), make_method(method), 50 * hk, hk, stepwise=True)
    assert np.isfinite(result.state[0]) and abs(result.state[0]) <= 1.0


@pytest.mark.parametrize("hk", [0.1, 2.0, 1e6])
def test_bdf2_on_decay_follows_the_bdf2_recurrence_after_an_sdirk2_start(hk):
    # the method's own steps: at h k = 2 its second step grows |x| (a transient of the recurrence
    # that advance refuses as not physical and redoes in halves)
    n = 12
    state, memory = np.array([1.0]), None
    for _ in range(n):
        step = BDF2().step(Decay(1.0), state, hk, memory)
        state, memory = step.state, step.memory
    x_prev, x = 1.0, SDIRK2().stability_function(-hk).real
    for _ in range(n - 1):  # (3/2 + z) x_{n+1} = 2 x_n - x_{n-1}/2, z = h k
        x_prev, x = x, (2.0 * x - 0.5 * x_prev) / (1.5 + hk)
    assert state[0] == pytest.approx(x, rel=1e-10, abs=1e-300)


def test_trapezoidal_rings_on_the_stiffest_component():
    # A-stable but not L-stable: R(-inf) = -1, the documented weakness
    result = advance(Decay(1.0), np.array([1.0]), Trapezoidal(), 1e8, 1e8, stepwise=True)
    assert result.state[0] == pytest.approx(-1.0, abs=1e-7)


@pytest.mark.parametrize("hw", [1e-2, 1.0, 1e2, 1e4])
def test_trapezoidal_keeps_the_energy_of_an_undamped_oscillator(hw):
    system = MassSpringSystem(particle_on_line_scene(k=1e4, m=1.0, c=0.0))
    h = hw / 100.0
    state = SecondOrderState(np.array([0.0, 1.0]), np.array([0.0, 3.0]))
    result = advance(system.bind((0.0, 0.0)), state, Trapezoidal(), 200 * h, h, stepwise=True)
    energy = sum(system.energy(state)), sum(system.energy(result.state))
    assert energy[1] == pytest.approx(energy[0], rel=1e-11)


def test_implicit_eulers_derived_two_by_two_map_is_the_exact_implicit_euler_map():
    # (I - h A) z1 = z0 + h w: the map derived from the one-stage tableau must be exactly this
    from integrator.stepping.closed_form import second_order_map

    for h, kappa, gamma, m in [(0.1, -100.0, -0.5, 2.0), (1e-4, -1e6, 0.0, 1.0), (3.0, 0.0, -2.0, 0.5)]:
        A = np.array([[0.0, 1.0], [kappa / m, gamma / m]])
        inverse = np.linalg.inv(np.eye(2) - h * A)
        S, e = second_order_map(make_method("implicit_euler"), h, kappa, gamma, m)
        np.testing.assert_allclose(np.array(S), inverse, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(e, inverse @ np.array([0.0, h / m]), rtol=1e-13, atol=1e-15)


# -- the step contract ---------------------------------------------------------------------

@pytest.mark.parametrize("method", list(METHODS))
def test_a_step_returns_a_result_and_leaves_its_input_alone(method):
    dynamics, state = nonlinear_chain()
    x, v = state.x.copy(), state.v.copy()
    result = make_method(method).step(dynamics, state, 1e-3)
    assert result.state.x.shape == x.shape and result.error is None and result.stats.linear_iterations >= 0
    assert (result.memory is not None) == make_method(method).history
    np.testing.assert_array_equal(state.x, x)
    np.testing.assert_array_equal(state.v, v)


@pytest.mark.parametrize("method", list(METHODS))
def test_capabilities_are_declared_consistently(method):
    scheme = make_method(method)
    assert not (scheme.history and scheme.linear_map_available)
    assert make_method(method) == scheme and hash(make_method(method)) == hash(scheme)


class ForcesOnly:
    """The nonlinear chain as an explicit step sees it: forces and masses, no Jacobian, no linear system."""

    def __init__(self, dynamics):
        self.order = dynamics.order
        self.forces, self.free_dofs, self.mass_per_dof = dynamics.forces, dynamics.free_dofs, dynamics.mass_per_dof


@pytest.mark.parametrize("method", list(METHODS))
def test_a_method_is_declared_explicit_exactly_when_its_step_needs_only_the_forces(method):
    # `explicit` is what the planner reads to give a method no linear solve, and what makes the
    # particle FMU watch the stability bound: declared, it must be what the step does
    scheme = make_method(method)
    dynamics, state = nonlinear_chain()
    if scheme.explicit:
        expected, found = scheme.step(dynamics, state, 1e-3).state, scheme.step(ForcesOnly(dynamics), state, 1e-3).state
        np.testing.assert_array_equal(found.x, expected.x)
        np.testing.assert_array_equal(found.v, expected.v)
    else:
        with pytest.raises(AttributeError):  # it linearizes: it asks for more than the forces
            scheme.step(ForcesOnly(dynamics), state, 1e-3)


@pytest.mark.parametrize("method", ADAPTIVE_METHODS)
def test_adaptive_methods_report_a_scaled_error_when_asked(method):
    dynamics, state = nonlinear_chain()
    result = make_method(method).step(dynamics, state, 1e-3, solver=None, error_norm=ErrorNorm(1e-6))
    assert isinstance(result.error, float) and 0.0 <= result.error < math.inf


def test_methods_with_different_parameters_are_different_configurations():
    assert ExtrapolatedEuler(3) != ExtrapolatedEuler(4) and ExtrapolatedEuler(3) == ExtrapolatedEuler(3)


@pytest.mark.parametrize("order", [0, 9, 2.5, True])
def test_extrapolation_order_out_of_range_is_refused_naming_it(order):
    with pytest.raises(ValueError, match="`order`"):
        ExtrapolatedEuler(order)


@pytest.mark.parametrize("error_order", [1, 3])
def test_pi_controller_exponent_comes_from_the_error_order(error_order):
    # a first step with error 2^-(q+1) proposes 0.9 * 2 times the step
    controller = PIController(error_order)
    step = make_method("implicit_euler").step(Decay(1.0), np.array([1.0]), 0.1)._replace(error=2.0 ** -(error_order + 1))
    decision = controller.decide(0.1, step, StepProposal(), False)
    assert decision.accept and decision.proposal.step == pytest.approx(0.1 * 0.9 * 2.0, rel=1e-12)


def test_pi_controller_rejects_and_shrinks_an_error_above_one():
    step = make_method("sdirk2").step(Decay(1.0), np.array([1.0]), 0.1)._replace(error=16.0)
    decision = PIController(1).decide(0.1, step, StepProposal(), False)
    assert not decision.accept and decision.proposal.step == pytest.approx(0.1 * 0.9 * 16.0 ** -0.5)


# -- adaptive stepping ------------------------------------------------------------------------

@pytest.mark.parametrize("method", list(METHODS))
def test_a_method_steps_adaptively_exactly_when_its_step_gives_an_error_estimate(method):
    # from each method's own step, not a list of names: asked for an error norm, a method with an
    # embedded estimate returns the scaled error; then advance with a tolerance lets the controller
    # choose the steps (more than the one fixed step h = 0 means) and refuses every other method
    scheme = make_method(method)
    system = MassSpringSystem(particle_on_line_scene(k=1e4))  # every method integrates second order
    dynamics, state = system.bind((1.0, 0.0)), SecondOrderState(np.array([0.0, 0.01]), np.zeros(2))
    estimates = scheme.step(dynamics, state, 1e-3, error_norm=ErrorNorm(1e-4)).error is not None
    assert (method in ADAPTIVE_METHODS) == estimates
    if estimates:
        result = advance(dynamics, state, scheme, 0.1, 0.0, tolerance=1e-4)
        assert result.substeps > 1 and result.proposal.step > 0
    else:
        with pytest.raises(StepFailure, match="has no error estimate"):
            advance(dynamics, state, scheme, 0.1, 0.0, tolerance=1e-4)


def tolerance_exponent(scheme) -> float:
    """Global error ~ tol^(p / (q + 1)): the controller holds the local error of the order-q companion,
    ~h^(q+1), to tol. The extrapolation accepts T_kk (order k) on the estimate of T_k,k-1: exponent 1."""
    if isinstance(scheme, ExtrapolatedEuler):
        return 1.0
    return scheme.order / (scheme.error_order + 1)


@pytest.mark.parametrize("method", ADAPTIVE_METHODS)
@pytest.mark.parametrize("tolerance", [1e-3, 1e-6])
def test_adaptive_global_error_on_decay_is_within_a_small_multiple_of_its_tolerance_law(method, tolerance):
    scheme = make_method(method)
    result = advance(Decay(5.0), np.array([1.0]), scheme, 1.0, 0.0, tolerance=tolerance)
    assert abs(result.state[0] - math.exp(-5.0)) < 10 * tolerance ** tolerance_exponent(scheme)


@pytest.mark.parametrize("method", ADAPTIVE_METHODS)
def test_adaptive_global_error_scales_with_the_tolerance_law(method):
    scheme = make_method(method)
    dynamics, state = nonlinear_chain()
    reference = reference_second_order(dynamics, state, 0.5)[:state.x.size]
    tolerances = [1e-5, 1e-6, 1e-7, 1e-8]
    errors = [np.max(np.abs(advance(dynamics, state, scheme, 0.5, 0.0, tolerance=tol).state.x - reference))
              for tol in tolerances]
    assert fitted_order(tolerances, errors) == pytest.approx(tolerance_exponent(scheme), abs=0.2)


@pytest.mark.parametrize("method", ADAPTIVE_METHODS)
def test_adaptive_steps_never_exceed_h_and_end_exactly_at_the_interval(method):
    taken = []
    scheme = make_method(method)
    original = type(scheme).step

    class Recording(type(scheme)):
        def step(self, dynamics, state, h, memory=None, **kwargs):
            taken.append(h)
            return original(self, dynamics, state, h, memory, **kwargs)

    recording = Recording.__new__(Recording)
    recording.__dict__.update(scheme.__dict__)
    result = advance(ParticleOnLineFirstOrder(1e3, 1.0, 5.0), np.array([0.0, 1.0]), recording, 0.7, 0.05,
                     tolerance=1e-4)
    assert max(taken) <= 0.05 and result.substeps + result.rejected_steps == len(taken)
    # x' = fx = 1 is integrated exactly: x(end) is the sum of the accepted steps
    assert result.state[0] == pytest.approx(0.7, rel=1e-14)


IMPLICIT_ADAPTIVE = [name for name in ADAPTIVE_METHODS if not METHODS[name].explicit]


@pytest.mark.parametrize("method", IMPLICIT_ADAPTIVE)
def test_adaptive_stiff_particle_is_not_held_to_the_explicit_stability_limit(method):
    # k = 1e6: explicit stepping needs h < 2e-6, i.e. 500 000 steps for one second
    dynamics = ParticleOnLineFirstOrder(1e6, 1.0, 1000.0)
    X0 = np.array([0.0, 1.0])
    result = advance(dynamics, X0, make_method(method), 1.0, 0.0, tolerance=1e-3)
    assert result.substeps < 500
    np.testing.assert_allclose(result.state, dynamics.exact(X0, 1.0), atol=1e-5)


def test_the_controller_holds_an_explicit_method_inside_its_stability_region():
    # k = 1e4: DOPRI5 is stable for h k <= 3.3; asked for 1e-3 it takes steps near that bound
    # (at least 1 / 3.3e-4 of them for one second) and stays on the solution instead of blowing up
    dynamics = ParticleOnLineFirstOrder(1e4, 1.0, 10.0)
    X0 = np.array([0.0, 1.0])
    result = advance(dynamics, X0, make_method("dopri5"), 1.0, 0.0, tolerance=1e-3)
    assert result.substeps >= 1.0 / (make_method("dopri5").stable_step_limit(1, 1e4)) * 0.9
    np.testing.assert_allclose(result.state, dynamics.exact(X0, 1.0), atol=1e-3)


@pytest.mark.parametrize("method", ADAPTIVE_METHODS)
def test_adaptive_simulation_carries_the_proposal_between_intervals(method):
    scheme = make_method(method)
    times, states = simulate(Decay(5.0), np.array([1.0]), scheme, t_end=1.0, interval=0.1, h=0.0, tolerance=1e-6)
    np.testing.assert_allclose([s[0] for s in states], np.exp(-5.0 * times), atol=10 * 1e-6 ** tolerance_exponent(scheme))


@pytest.mark.parametrize("method", [m for m in METHODS if m not in ADAPTIVE_METHODS and m != "symplectic_euler"])
def test_adaptive_stepping_is_refused_for_methods_without_an_error_estimate(method):
    with pytest.raises(StepFailure, match=f"method '{method}' has no error estimate"):
        advance(Decay(1.0), np.array([1.0]), make_method(method), 1.0, 0.1, tolerance=1e-3)


@pytest.mark.parametrize("tolerance", [-1e-3, math.nan, math.inf])
def test_bad_tolerance_is_refused_with_its_value(tolerance):
    with pytest.raises(ValueError, match="tolerance"):
        advance(Decay(1.0), np.array([1.0]), SDIRK2(), 1.0, 0.1, tolerance=tolerance)


@pytest.mark.parametrize("method", ADAPTIVE_METHODS)
def test_an_unreachable_tolerance_fails_loudly_and_leaves_the_state(method):
    state = np.array([1.0])
    with pytest.raises(StepFailure, match="cannot be met"):
        advance(Decay(1.0), state, make_method(method), 1.0, 0.1, tolerance=1e-300)
    assert state[0] == 1.0


@pytest.mark.parametrize("method", ADAPTIVE_METHODS)
def test_adaptive_second_order_chain_is_accurate(method):
    setup = load_scene("chain:5")
    system = MassSpringSystem(setup.scene)
    dynamics = system.bind(np.array([1.0, 0.0, 0.0]))
    state = system.initial_state(setup.positions, setup.velocities)
    reference = reference_second_order(dynamics, state, 0.2)
    result = advance(dynamics, state, make_method(method), 0.2, 0.0, tolerance=1e-6)
    assert np.max(np.abs(result.state.x - reference[:state.x.size])) < 1e-4


# -- the extrapolated Euler: order control, large steps --------------------------------------

def test_extrapolation_raises_its_order_for_tight_tolerances_and_keeps_it_in_range():
    dynamics, state = nonlinear_chain()
    loose = advance(dynamics, state, ExtrapolatedEuler(), 0.5, 0.0, tolerance=1e-3).proposal.order
    tight = advance(dynamics, state, ExtrapolatedEuler(), 0.5, 0.0, tolerance=1e-10).proposal.order
    assert 2 <= loose < tight <= MAX_ORDER and tight > FIRST_COLUMN


@pytest.fixture(scope="module")
def long_chain():
    """chain:500 and a tight reference after H = 0.025 s, the step where an unguarded prototype diverged."""
    setup = load_scene("chain:500")
    system = MassSpringSystem(setup.scene)
    dynamics = system.bind(np.array([1.0, 0.0, 0.0]))
    state = system.initial_state(setup.positions, setup.velocities)
    y0 = state.flat()
    reference = solve_ivp(dynamics.first_order_rhs, (0.0, 0.025), y0, method="Radau", rtol=1e-11, atol=1e-11,
                          jac=dynamics.first_order_jacobian).y[:state.x.size, -1]
    return dynamics, state, reference


@pytest.mark.parametrize("order", [2, 6, 8])
def test_fixed_extrapolation_splits_a_diverging_macro_step_instead_of_returning_garbage(long_chain, order):
    # unguarded, the table's rows disagree by orders of magnitude more than they move
    # (a prototype returned errors of 1e14 here); split, the step is a stable large step
    # of a 50 m chain: centimetres off, as a fixed step this long must be
    dynamics, state, reference = long_chain
    result = advance(dynamics, state, ExtrapolatedEuler(order), 0.025, 0.025)
    assert result.rejected_steps > 0
    assert np.max(np.abs(result.state.x - reference)) < 0.1


def test_adaptive_extrapolation_rejects_and_shrinks_a_large_first_step(long_chain):
    dynamics, state, reference = long_chain
    result = advance(dynamics, state, ExtrapolatedEuler(), 0.025, 0.025, tolerance=1e-6)
    assert result.rejected_steps > 0 and result.proposal.step < 0.025
    assert np.max(np.abs(result.state.x - reference)) < 1e-5


def test_the_particles_stability_note_names_the_bound_it_exceeds():
    """Explicit Euler on X' = -k X is stable for h k <= 2: at k = 100, h = 0.03 it is not."""
    from integrator import make_method
    from integrator.methods.stability import particle_stability_note

    note = particle_stability_note(make_method("explicit_euler"), 1, 100.0, 1.0, 0.0, 0.03)
    assert "h*k = 3 exceeds" in note and "h < 0.02 s" in note
    assert particle_stability_note(make_method("explicit_euler"), 1, 100.0, 1.0, 0.0, 0.019) == ""
    assert particle_stability_note(make_method("implicit_euler"), 2, 1e6, 1.0, 0.0, 1.0) == ""

"""Steppers against exact discrete solutions, analytic solutions and invariants."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from integrator import (
    ConjugateGradient,
    Decay,
    ExplicitEuler,
    LinearizedImplicitEuler,
    MassSpringSystem,
    NewtonImplicitEuler,
    ParticleOnLineFirstOrder,
    PenaltyLines,
    Scene,
    SecondOrderState,
    Springs,
    StepFailure,
    SymplecticEuler,
    advance,
    particle_on_line_scene,
)
from tests.helpers import fitted_order

IMPLICIT = [LinearizedImplicitEuler, NewtonImplicitEuler]


# -- first order: the slides' exact discrete solutions --------------------
@pytest.mark.parametrize("k", [1.0, 1e2, 1e4, 1e6, 1e8])
@pytest.mark.parametrize("stepper", IMPLICIT)
def test_implicit_euler_decay_is_x0_over_1_plus_hk_to_the_n(k, stepper):
    h, n = 1e-3, 50
    result = advance(Decay(k=k), np.array([1.0]), stepper(), n * h, h)
    # X0 + dX cancels: each step's round-off is amplified by (1 + h k).
    roundoff = 4 * n * (1 + h * k) * np.finfo(float).eps
    np.testing.assert_allclose(result.state, [(1 + h * k) ** -n], rtol=roundoff)


@pytest.mark.parametrize("hk", [0.1, 1.0, 1.5, 1.9])
def test_explicit_euler_decay_is_x0_times_1_minus_hk_to_the_n(hk):
    k, n = 10.0, 30
    h = hk / k
    result = advance(Decay(k=k), np.array([1.0]), ExplicitEuler(), n * h, h)
    np.testing.assert_allclose(result.state, [(1 - hk) ** n], rtol=1e-12)


@pytest.mark.parametrize("stepper", IMPLICIT)
def test_implicit_particle_on_line_approaches_fy_over_k_geometrically(stepper):
    k, fx, fy, h, n = 1e6, 2.0, 5e3, 1e-2, 20
    dynamics = ParticleOnLineFirstOrder(k=k, fx=fx, fy=fy)
    X = advance(dynamics, np.array([0.5, 1.0]), stepper(), n * h, h).state
    equilibrium = fy / k
    np.testing.assert_allclose(X, [0.5 + fx * n * h, equilibrium + (1.0 - equilibrium) / (1 + h * k) ** n], rtol=1e-12)


def test_newton_first_iteration_is_the_linearized_step():
    # On a linear system the linearized step solves implicit Euler exactly,
    # so Newton must return it (to round-off) and stop after the check iteration.
    dynamics = ParticleOnLineFirstOrder(k=3e3, fx=1.0, fy=-2.0)
    X0 = np.array([0.1, 0.4])
    linearized = LinearizedImplicitEuler().step(dynamics, X0, 1e-2).state
    newton, stats = NewtonImplicitEuler().step(dynamics, X0, 1e-2)[:2]
    np.testing.assert_allclose(newton, linearized, rtol=1e-14)
    assert stats.newton_iterations == 2


def test_symplectic_euler_refuses_a_first_order_system():
    with pytest.raises(StepFailure, match="second-order"):
        SymplecticEuler().step(Decay(k=1.0), np.array([1.0]), 0.1)


# -- second order --------------------------------------------------------
def oscillator(k=400.0, m=1.0, c=0.0):
    return MassSpringSystem(particle_on_line_scene(k=k, m=m, c=c))


@pytest.mark.parametrize("stepper", IMPLICIT)
@pytest.mark.parametrize("hw", [1e-2, 1.0, 1e3])
def test_implicit_euler_energy_factor_on_undamped_oscillator_is_one_over_1_plus_h2w2(stepper, hw):
    system = oscillator()
    w = math.sqrt(400.0)
    h = hw / w
    state = SecondOrderState(np.array([0.0, 0.3]), np.array([0.0, -1.0]))
    before = sum(system.energy(state))
    after_state = stepper().step(system.bind((0.0, 0.0)), state, h).state
    np.testing.assert_allclose(sum(system.energy(after_state)) / before, 1.0 / (1.0 + hw**2), rtol=1e-10)


def test_explicit_euler_energy_factor_on_undamped_oscillator_is_1_plus_h2w2():
    system = oscillator()
    h = 0.01
    state = SecondOrderState(np.array([0.0, 0.3]), np.array([0.0, -1.0]))
    after = ExplicitEuler().step(system.bind(), state, h).state
    np.testing.assert_allclose(sum(system.energy(after)) / sum(system.energy(state)), 1 + h * h * 400.0, rtol=1e-12)


def test_symplectic_euler_is_stable_up_to_hw_2():
    system = oscillator()
    h = 1.9 / 20.0
    state = SecondOrderState(np.array([0.0, 1.0]), np.zeros(2))
    final = advance(system.bind(), state, SymplecticEuler(), 300 * h, h).state
    assert np.max(np.abs(final.x)) < 10.0


def test_symplectic_euler_past_hw_2_is_refused_as_growing():
    system = oscillator()
    h = 2.1 / 20.0
    state = SecondOrderState(np.array([0.0, 1.0]), np.zeros(2))
    with pytest.raises(StepFailure, match="grows a decaying mode .* not physical"):
        advance(system.bind(), state, SymplecticEuler(), 300 * h, h)


def analytic_oscillator_y(t, y0, w):
    return y0 * np.cos(w * t)


@pytest.mark.parametrize("stepper", [LinearizedImplicitEuler, NewtonImplicitEuler, SymplecticEuler, ExplicitEuler])
def test_second_order_steppers_converge_with_order_one(stepper):
    system, w, y0, t_end = oscillator(k=4.0), 2.0, 1.0, 1.0
    steps = np.array([1e-2, 5e-3, 2.5e-3, 1.25e-3])
    errors = []
    for h in steps:
        state = SecondOrderState(np.array([0.0, y0]), np.zeros(2))
        final = advance(system.bind(), state, stepper(), t_end, h).state
        errors.append(abs(final.x[1] - analytic_oscillator_y(t_end, y0, w)))
    assert fitted_order(steps, errors) == pytest.approx(1.0, abs=0.1)


def chain(n=5, *, damping=0.0, rest=1.0, stiffness=1e4):
    positions = np.zeros((n, 2))
    positions[:, 0] = np.arange(n) * 1.2  # stretched: tension keeps the Jacobian definite
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    scene = Scene(
        mass=np.full(n, 0.1),
        pinned=np.array([True] + [False] * (n - 1)),
        dim=2,
        springs=Springs.create(pairs, stiffness, rest, damping),
        gravity=np.array([0.0, -9.81]),
        handle=n - 1,
    )
    system = MassSpringSystem(scene)
    return system, system.initial_state(positions)


@pytest.mark.parametrize("stepper", [ExplicitEuler(), SymplecticEuler(), LinearizedImplicitEuler(), NewtonImplicitEuler()])
def test_pinned_particles_do_not_move(stepper):
    system, state = chain()
    final = advance(system.bind((3.0, 1.0)), state, stepper, 0.05, 1e-4).state
    np.testing.assert_array_equal(final.x[:2], state.x[:2])
    np.testing.assert_array_equal(final.v[:2], 0.0)


def test_conjugate_gradient_path_matches_the_direct_path_on_the_same_system():
    # a CG policy takes the definite spring Jacobian (CG needs a symmetric positive definite
    # matrix): a direct solve of the system with that Jacobian gives the same steps
    system, state = chain(n=30)
    definite = MassSpringSystem(system.scene, definite_jacobian=True)
    direct = advance(definite.bind((0.0, 5.0)), state, LinearizedImplicitEuler(), 0.1, 1e-2).state
    cg = advance(system.bind((0.0, 5.0)), state, LinearizedImplicitEuler(), 0.1, 1e-2,
                 solver=ConjugateGradient(rtol=1e-13))
    assert cg.linear_iterations > 0 and cg.plan.definite_jacobian
    np.testing.assert_allclose(cg.state.x, direct.x, rtol=1e-9, atol=1e-12)


def test_newton_solves_the_implicit_equations_of_nonlinear_springs():
    system, state = chain(damping=0.5)
    state = SecondOrderState(state.x, np.r_[0.0, 0.0, np.ones(state.v.shape[0] - 2) * 3.0])
    dynamics, h = system.bind((5.0, 2.0)), 1e-2
    newton = NewtonImplicitEuler(tol=1e-12).step(dynamics, state, h).state
    linearized = LinearizedImplicitEuler().step(dynamics, state, h).state

    def residual(s):
        f = dynamics.evaluate(state.x + h * s.v, s.v).f
        r = system.mass_per_dof * (s.v - state.v) - h * f
        return np.max(np.abs(r[system.free_dofs]))

    assert residual(newton) < 1e-9
    assert residual(linearized) > 1e3 * residual(newton)


def test_newton_that_cannot_converge_raises_and_keeps_the_state():
    system, state = chain(damping=0.5)
    state = SecondOrderState(state.x, np.r_[0.0, 0.0, np.ones(state.v.shape[0] - 2) * 3.0])
    x_before = state.x.copy()
    with pytest.raises(StepFailure, match="did not converge in 1 iterations"):
        NewtonImplicitEuler(max_iterations=1).step(system.bind((5.0, 2.0)), state, 1e-2)
    np.testing.assert_array_equal(state.x, x_before)


# -- invariants over random scenes ---------------------------------------
@st.composite
def linear_scenes(draw):
    """Random scenes with a constant Jacobian: zero-rest-length springs and penalty lines."""
    n = draw(st.integers(2, 6))
    dim = draw(st.sampled_from([2, 3]))
    decades = st.floats(0.0, 8.0)
    masses = np.array([10 ** draw(st.floats(-2, 2)) for _ in range(n)])
    pairs = np.array([[i, i + 1] for i in range(n - 1)])
    stiffness = np.array([10 ** draw(decades) for _ in range(n - 1)])
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    scene = Scene(
        mass=masses,
        pinned=np.zeros(n, dtype=bool),
        dim=dim,
        springs=Springs.create(pairs, stiffness, 0.0, 0.0),
        penalty_lines=PenaltyLines.create([0], [np.zeros(dim)], [np.eye(dim)[0]], [10 ** draw(decades)]),
        handle=n - 1,
    )
    h = 10 ** draw(st.floats(-6, 0))
    return MassSpringSystem(scene), rng.normal(size=n * dim), rng.normal(size=n * dim), h


@settings(max_examples=60, deadline=None)
@given(linear_scenes())
def test_implicit_euler_never_increases_energy_of_undamped_linear_springs(case):
    system, x, v, h = case
    state = SecondOrderState(x, v)
    before = sum(system.energy(state))
    after = LinearizedImplicitEuler().step(system.bind(), state, h).state
    assert sum(system.energy(after)) <= before * (1 + 1e-12) + 1e-300

"""Stability stress tests: step-size sweeps over eleven decades, explicit thresholds found by bisection,
invariants over random scenes (hypothesis), and long runs.

The long runs are marked ``slow`` at full length (10^6 steps); CI runs the
same tests at 10^4 steps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from integrator import (
    METHODS,
    Decay,
    MassSpringSystem,
    NewtonImplicitEuler,
    ParticleOnLineFirstOrder,
    Scene,
    SecondOrderState,
    Springs,
    StepFailure,
    Trapezoidal,
    LinearizedImplicitEuler,
    advance,
    make_method,
    particle_on_line_scene,
    simulate,
)

PRODUCT_SWEEP = np.logspace(-3, 8, 23)  # h k (first order) or h w (second order)
FIRST_ORDER_METHODS = [name for name in METHODS if name != "symplectic_euler"]


def amplitude_after(stepper, dynamics, state, h, steps, *, rate=1.0):
    """The largest |position| or |velocity| / ``rate`` after ``steps`` steps of ``h`` (inf once non-finite)."""
    try:
        result = advance(dynamics, state, stepper, steps * h, h, stepwise=True)
    except StepFailure:
        return math.inf
    final = result.state
    values = final if isinstance(final, np.ndarray) else np.concatenate([final.x, final.v / rate])
    return float(np.max(np.abs(values)))


# -- sweeps over h k and h w --------------------------------------------------------

@pytest.mark.parametrize("method", FIRST_ORDER_METHODS)
def test_first_order_sweep_stays_finite_and_bounded_wherever_the_method_is_stable(method):
    stepper = make_method(method)
    limit = stepper.stable_step_limit(1, 1.0)  # k = 1, so h = h k
    for hk in PRODUCT_SWEEP:
        amplitude = amplitude_after(stepper, Decay(1.0), np.array([1.0]), hk, 200)
        if hk <= limit:
            assert amplitude <= 1.0, (method, hk, amplitude)
        else:
            assert amplitude > 1.0, (method, hk, amplitude)  # and where it is not, it grows


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("damping_ratio", [0.0, 0.1])
def test_second_order_sweep_stays_finite_and_bounded_wherever_the_method_is_stable(method, damping_ratio):
    stepper = make_method(method)
    w = 1.0
    system = MassSpringSystem(particle_on_line_scene(k=w * w, m=1.0, c=2.0 * damping_ratio * w))
    state = SecondOrderState(np.array([0.0, 1.0]), np.array([0.0, 0.0]))
    limit = stepper.stable_step_limit(2, w, damping_ratio)
    checked = 0
    for hw in PRODUCT_SWEEP:
        if hw > limit:
            continue
        # symplectic Euler's modified energy allows amplitudes up to 1 / sqrt(1 - (h w / 2)^2)
        bound = 1.0 / math.sqrt(max(1e-12, 1.0 - (hw / 2) ** 2)) if method == "symplectic_euler" else 1.0 + 1e-9
        amplitude = amplitude_after(stepper, system.bind((0.0, 0.0)), state, hw / w, 400)
        assert amplitude <= 1.01 * bound, (method, hw, amplitude)
        checked += 1
    assert checked >= (0 if limit == 0 else 3)


def bisect_threshold(unstable, low, high, iterations=20):
    """The boundary of ``unstable`` (False at ``low``, True at ``high``), by bisection in log space."""
    assert not unstable(low) and unstable(high)
    for _ in range(iterations):
        middle = math.sqrt(low * high)
        low, high = (low, middle) if unstable(middle) else (middle, high)
    return math.sqrt(low * high)


@pytest.mark.parametrize("k", [1.0, 1e3, 1e6])
def test_explicit_euler_blow_up_threshold_found_by_bisection_is_two_over_k(k):
    stepper = make_method("explicit_euler")

    def grows(h):
        return amplitude_after(stepper, Decay(k), np.array([1.0]), h, 300) > 1.0

    assert bisect_threshold(grows, 0.5 / k, 8.0 / k) == pytest.approx(2.0 / k, rel=0.01)


@pytest.mark.parametrize("w", [1.0, 1e3])
def test_symplectic_euler_is_stable_up_to_h_w_equal_two(w):
    stepper = make_method("symplectic_euler")
    system = MassSpringSystem(particle_on_line_scene(k=w * w, m=1.0))
    state = SecondOrderState(np.array([0.0, 1.0]), np.array([0.0, 0.0]))

    def blows_up(h):  # inside the region the amplitude stays below ~1 / sqrt(1 - (h w / 2)^2)
        return amplitude_after(stepper, system.bind((0.0, 0.0)), state, h, 600, rate=w) > 1e3

    assert bisect_threshold(blows_up, 0.5 / w, 8.0 / w) * w == pytest.approx(2.0, rel=0.01)


# -- invariants over random scenes ------------------------------------------------------

@st.composite
def random_scenes(draw, *, linear: bool):
    """3-D scenes of 2-6 particles: masses over four decades, stiffness over eight, one particle maybe pinned.

    ``linear``: zero rest lengths (the force is linear in the positions);
    otherwise rest lengths from 0.3x (compressed) to 2x (stretched) the initial distances.
    """
    n = draw(st.integers(2, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    pairs = pairs[rng.random(len(pairs)) < 0.7] if len(pairs) > 1 else pairs
    if len(pairs) == 0:
        pairs = np.array([(0, 1)])
    positions = rng.uniform(-1.0, 1.0, (n, 3))
    distances = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    rest = np.zeros(len(pairs)) if linear else distances * rng.uniform(0.3, 2.0, len(pairs))
    stiffness = 10.0 ** rng.uniform(0.0, 8.0, len(pairs))
    mass = 10.0 ** rng.uniform(-2.0, 2.0, n)
    pinned = np.zeros(n, dtype=bool)
    if draw(st.booleans()):
        pinned[0] = True
    velocities = rng.uniform(-1.0, 1.0, (n, 3))
    velocities[pinned] = 0.0
    scene = Scene(mass=mass, pinned=pinned, dim=3, springs=Springs.create(pairs, stiffness, rest))
    h = 10.0 ** draw(st.floats(-4.0, 0.0))
    return scene, positions.ravel(), velocities.ravel(), h


FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FAST
@given(random_scenes(linear=True))
def test_implicit_euler_never_increases_the_energy_of_undamped_linear_springs(setup):
    scene, x, v, h = setup
    system = MassSpringSystem(scene)
    state = SecondOrderState(x, v)
    after = LinearizedImplicitEuler().step(system.bind(), state, h).state
    before, new = sum(system.energy(state)), sum(system.energy(after))
    assert new <= before * (1 + 1e-10) + 1e-300


@FAST
@given(random_scenes(linear=True))
def test_trapezoidal_keeps_the_energy_of_undamped_linear_springs(setup):
    scene, x, v, h = setup
    system = MassSpringSystem(scene)
    state = SecondOrderState(x, v)
    after = Trapezoidal().step(system.bind(), state, h).state
    # round-off of a solve whose matrix has condition up to h^2 k / m ~ 1e10
    assert sum(system.energy(after)) == pytest.approx(sum(system.energy(state)), rel=1e-5)


def newton_correction(system, x0, v0, state, h):
    """The next Newton correction of the implicit Euler equations at ``state`` (zero at a solution)."""
    evaluation = system.evaluate(state.x, state.v)
    free = system.free_dofs
    residual = system.mass_per_dof * (state.v - v0) - h * evaluation.f
    matrix = (np.diag(system.mass_per_dof) - h * evaluation.dfdv.toarray() - h * h * evaluation.dfdx.toarray())
    return np.linalg.solve(matrix[np.ix_(free, free)], -residual[free])


@FAST
@given(random_scenes(linear=False))
def test_newton_implicit_euler_converges_or_reports_failure_never_a_wrong_state(setup):
    scene, x, v, h = setup
    system = MassSpringSystem(scene)
    state = SecondOrderState(x, v)
    try:
        after, stats = NewtonImplicitEuler().step(system.bind(), state, h)[:2]
    except StepFailure as failure:
        assert "did not converge" in failure.message or "linear solve" in failure.message
        return
    assert after.is_finite()
    np.testing.assert_allclose(after.x, x + h * after.v, rtol=1e-14, atol=1e-14)
    correction = newton_correction(system, x, v, after, h)
    assert np.max(np.abs(correction) / (1.0 + np.abs(after.v[system.free_dofs]))) < 1e-8


@FAST
@given(random_scenes(linear=False))
def test_compressed_springs_get_a_positive_definite_system_with_the_definite_jacobian(setup):
    # What CG needs: compression is clamped (no negative geometric stiffness), so
    # M - h df/dv - h^2 df/dx is symmetric positive definite at any step.
    scene, x, v, h = setup
    dynamics = MassSpringSystem(scene, definite_jacobian=True).bind()
    matrix = dynamics.free_system_matrix(dynamics.evaluate(x, v), h).toarray()
    np.testing.assert_allclose(matrix, matrix.T, rtol=1e-12, atol=1e-12 * np.abs(matrix).max())
    assert np.linalg.eigvalsh(matrix).min() > 0


@FAST
@given(random_scenes(linear=False))
def test_compressed_springs_with_the_exact_jacobian_give_the_linearized_step_or_a_failure(setup):
    # advance refuses a non-finite state by itself; a step it returns in one piece must also be the
    # step: the velocity change solves Baraff-Witkin's system with the exact (indefinite under
    # compression) Jacobian, (M - h df/dv - h^2 df/dx) dv = h (f + h df/dx v0) on the free dofs, and
    # x1 = x0 + h v1. (A step the guard found not physical is redone in halves, rejected_steps > 0:
    # that state is two linearized steps, tested with the guard.)
    scene, x, v, h = setup
    system = MassSpringSystem(scene)
    try:
        result = advance(system.bind(), SecondOrderState(x, v), LinearizedImplicitEuler(), h, h)
    except StepFailure:
        return
    if result.rejected_steps:
        return
    assert not result.plan.definite_jacobian  # a small scene is solved directly, with the exact Jacobian
    after, free = result.state, system.free_dofs
    evaluation = system.evaluate(x, v)
    matrix = (np.diag(system.mass_per_dof) - h * evaluation.dfdv.toarray()
              - h * h * evaluation.dfdx.toarray())[np.ix_(free, free)]
    rhs = h * (evaluation.f + h * (evaluation.dfdx @ v))[free]
    dv = after.v - v
    residual = matrix @ dv[free] - rhs
    assert np.linalg.norm(residual) <= 1e-10 * (np.linalg.norm(matrix) * np.linalg.norm(dv[free]) + np.linalg.norm(rhs))
    assert not np.any(np.delete(dv, free))  # pinned particles keep their (zero) velocity
    np.testing.assert_allclose(after.x, x + h * after.v, rtol=1e-14, atol=1e-14)


# -- long runs ------------------------------------------------------------------------

LONG_RUNS = [pytest.param(10_000, id="1e4"), pytest.param(1_000_000, id="1e6", marks=pytest.mark.slow)]


@pytest.mark.parametrize("steps", LONG_RUNS)
def test_long_stiff_run_stays_on_the_exact_discrete_solution(steps):
    # h k = 1e6, stepped one by one: y_n = y* + (y0 - y*) / (1 + h k)^n, x_n = x0 + n h fx
    k, h, fx, fy = 1e6, 1.0, 0.5, 3e6
    dynamics = ParticleOnLineFirstOrder(k, fx, fy)
    X = np.array([0.25, 1.0])
    stepper = LinearizedImplicitEuler()
    chunk = 1000
    for done in range(0, steps, chunk):
        X = advance(dynamics, X, stepper, chunk * h, h, stepwise=True).state
        n = done + chunk
        y_exact = fy / k + (1.0 - fy / k) * (1.0 + h * k) ** -float(n)
        assert abs(X[1] - y_exact) <= 1e-12 * abs(y_exact)
        assert abs(X[0] - (0.25 + n * h * fx)) <= 1e-12 * (0.25 + n * h * fx)


@pytest.mark.parametrize("steps", LONG_RUNS)
def test_long_run_times_come_from_the_step_counter_without_drift(steps):
    interval = 0.1  # not a binary fraction: summing it would drift
    times, states = simulate(Decay(1e6), np.array([1.0]), LinearizedImplicitEuler(),
                             t_end=steps * interval, interval=interval, h=interval)
    assert len(times) == steps + 1
    np.testing.assert_array_equal(times[:-1], np.arange(steps) * interval)
    assert times[-1] == steps * interval
    accumulated = 0.0
    for _ in range(steps):
        accumulated += interval
    assert accumulated != times[-1]  # what adding the interval step by step would have given


# -- a stiff nonlinear scene at co-simulation-sized steps -------------------------------
#
# Issue 22's scene: a chain of 20 light masses (k = 1e6 N/m, damping along the springs) hanging at rest, dragged
# sideways at its free end. Its motion is a slow swing; the stiff springs only hold their lengths (strain about
# 1e-4). Linearized steps of 0.01-0.05 s extrapolate the swing's rotation, stretch the springs and returned states
# kilometres off with OK; a step must now be physical (handle within the swing of a tight reference, strain within
# 10x the reference's) or be refused.

COMPILED = None  # the kernels, as a host runs them (the numpy path is checked against them in test_kernels)
SWUNG_CHAIN_STEPS = [0.05, 0.02, 0.01, 0.005]
SWING_TIME, SWING_OUTPUT = 0.5, 0.05
IMPLICIT = [name for name, cls in METHODS.items() if not cls.explicit]


def swung_chain():
    from integrator.model.builders import hanging_chain

    setup = hanging_chain(20, stiffness=1e6, damping=1.0)
    system = MassSpringSystem(setup.scene)
    return system, system.initial_state(setup.positions)


def swing(method, h, *, tolerance=0.0):
    """The handle every SWING_OUTPUT s and the largest strain, dragged by (1, 0, 0) N."""
    from integrator.model.builders import max_strain

    system, state = swung_chain()
    dynamics, stepper = system.bind((1.0, 0.0, 0.0)), make_method(method)
    handles, strain, proposal = [state.x[-3:]], 0.0, None
    for _ in range(round(SWING_TIME / SWING_OUTPUT)):
        result = advance(dynamics, state, stepper, SWING_OUTPUT, h, tolerance=tolerance, proposal=proposal, compiled=COMPILED)
        state, proposal = result.state, result.proposal
        handles.append(state.x[-3:])
        strain = max(strain, max_strain(system.scene, state.x.reshape(-1, 3)))
    return np.array(handles), strain


@pytest.fixture(scope="module")
def swing_reference():
    return swing("rosenbrock", SWING_OUTPUT, tolerance=1e-9)


@pytest.mark.parametrize("h", SWUNG_CHAIN_STEPS)
@pytest.mark.parametrize("method", IMPLICIT)
def test_a_swung_stiff_chain_is_physical_or_refused_at_any_step(swing_reference, method, h):
    reference, reference_strain = swing_reference
    try:
        handles, strain = swing(method, h)
    except StepFailure:
        return  # refused with a message: allowed, never a wrong state
    excursion = float(np.max(np.linalg.norm(reference - reference[0], axis=1)))
    assert float(np.max(np.linalg.norm(handles - reference, axis=1))) <= excursion
    assert strain <= 10.0 * reference_strain


@pytest.mark.parametrize("method, h", [("explicit_euler", 0.05), ("symplectic_euler", 0.0167), ("dopri5", 0.05)])
def test_an_explicit_blow_up_that_stays_finite_is_refused(method, h):
    """Past their bounds these once returned the swung chain 1e18 m and more off, with OK (finite numbers)."""
    system, state = swung_chain()
    with pytest.raises(StepFailure, match="a blow-up past its stability bound"):
        for _ in range(round(SWING_TIME / SWING_OUTPUT)):
            state = advance(system.bind((1.0, 0.0, 0.0)), state, make_method(method), SWING_OUTPUT, h).state


@pytest.mark.parametrize("method", [name for name, cls in METHODS.items() if cls.explicit])
def test_a_small_explicit_step_from_rest_is_not_refused(method):
    """Explicit Euler's first step from rest creates all the energy it moves: correct to first order, not a blow-up."""
    system, state = swung_chain()
    result = advance(system.bind((1.0, 0.0, 0.0)), state, make_method(method), 1e-5, 1e-5)
    assert result.substeps == 1 and result.state.is_finite()


# -- a higher-order explicit method just past its bound ---------------------------------------------

FALLING_CLOTH_WIDTH = 20  # cloth:20 at the FMU defaults (k = 1e3, undamped): dopri5's bound lies near h = 1.2e-3
FALLING_CLOTH_OUTPUT = 0.05  # s


def falling_cloth_energies(h: float) -> list[float]:
    """Kinetic plus elastic energy after each of four intervals of fixed-step dopri5 at ``h``, until one is refused."""
    from integrator.model.builders import cloth
    setup = cloth(FALLING_CLOTH_WIDTH)
    system = MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    energies = []
    for _ in range(4):
        try:
            state = advance(system.bind((1.0, 0.0, 0.0)), state, make_method("dopri5"), FALLING_CLOTH_OUTPUT, h).state
        except StepFailure as failure:
            assert "a blow-up past its stability bound" in str(failure)
            break
        energies.append(sum(system._kinetic_and_elastic(state)))
    return energies


@pytest.fixture(scope="module")
def falling_cloth_reference():
    return falling_cloth_energies(5e-4)


def test_dopri5_just_past_its_bound_is_refused_before_its_energy_leaves_the_motions(falling_cloth_reference):
    """At h = 1.3e-3 its blow-up starts slowly: the third interval once created 17 % of the energy, the fourth 20x
    it, both with OK, the first-order methods' allowance (1000x the energy held) letting them through."""
    energies = falling_cloth_energies(1.3e-3)
    assert len(energies) < 4
    for energy, reference in zip(energies, falling_cloth_reference):
        assert abs(energy - reference) <= 0.01 * reference


def test_dopri5_just_inside_its_bound_is_not_refused(falling_cloth_reference):
    energies = falling_cloth_energies(1.1e-3)
    assert len(energies) == 4
    np.testing.assert_allclose(energies, falling_cloth_reference, rtol=1e-3)

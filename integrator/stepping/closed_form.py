"""Closed-form advance of decoupled linear systems: the cost does not grow with the substep count.

The particle on a line is two independent scalar equations (first order,
``X' = [fx, fy - k y]``) or two independent 2x2 systems (second order, one
per axis, ``m p'' = b + kappa p + gamma v``). With the input ``b`` held over a
communication step each is linear time-invariant, so every one-step method is an
affine map per substep and ``n`` substeps are that map's ``n``-th power. The
map is derived from the method itself, from its
:meth:`~integrator.methods.base.Method.linear_increment` (its stage
structure on ``y' = A y + w``), never written a second time by hand:

* first order, ``X -> a X + c b``: ``X_n = X* + a^n (X0 - X*)`` with the fixed
  point ``X* = -b / lam`` (every consistent one-step method keeps the ODE's
  equilibrium on a linear problem); ``a^n - 1`` is computed as
  ``expm1(n log1p(a - 1))`` from an ``a - 1`` the stepper gives without
  cancellation (``a - 1 = Psi lam``), so tiny ``h lam`` loses no digits;
* second order, ``z -> S z + b e`` with ``z = (p, v)``: ``z_n = S^n z + b G_n``,
  ``G_n = (I + S + ... + S^(n-1)) e``, by repeated squaring (exact up to
  ~``log2 n`` ulps).

The powered maps depend on the method, the step, the substep count and the
coefficients, not on the state or the input, so they are memoised
(:func:`functools.lru_cache`, keys are exactly their arguments: nothing to
invalidate): a run with unchanged parameters pays for the powers once, and
then plain Python floats, no numpy/scipy per-call overhead.

A dynamics object offers this path through ``decoupled_modes()``, returning
``("first", rates, inputs)`` with tuples ``rates[i] = lam``, ``inputs[i] = b``
(``X_i' = lam X_i + b``), or ``("second", coefficients, inputs)`` with
``coefficients[i] = (kappa, gamma, m)`` (``m = None`` for a pinned dof) and
``inputs[i] = b``; None when the dynamics are coupled. The coefficient tuples
are the cache keys, the inputs are not. Whether the path is taken is decided
by :func:`integrator.stepping.plan.plan`.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np

from ..errors import StepFailure
from .guard import AMPLITUDE_GROWTH_LIMIT, ENERGY_GAIN_LIMIT, energy_message, first_order_growth, growth_message, \
    second_order_growth
from .plan import LTI_MAX_DOFS

#: The log of the amplitude growth a prepared interval may give a passive mode.
LOG_GROWTH_LIMIT = math.log(AMPLITUDE_GROWTH_LIMIT)

#: Distinct (method, step, substeps, coefficients) combinations remembered.
POWER_CACHE_SIZE = 512
#: Powered maps of coupled scenes kept per system: (2 ndof + 4)^2 doubles each (4.8 MB at 384 dofs).
LTI_CACHE_ENTRIES = 32


def _compose(first, second):
    """Affine maps on R^2 as ``((s00, s01, s10, s11), (d0, d1))``: ``first`` after ``second``."""
    (a00, a01, a10, a11), (p0, p1) = first
    (b00, b01, b10, b11), (q0, q1) = second
    return ((a00 * b00 + a01 * b10, a00 * b01 + a01 * b11, a10 * b00 + a11 * b10, a10 * b01 + a11 * b11),
            (a00 * q0 + a01 * q1 + p0, a10 * q0 + a11 * q1 + p1))


def affine_power(matrix, offset, n: int):
    """``(S^n, (I + S + ... + S^(n-1)) d)``: ``n`` applications of ``z -> S z + d`` on R^2 at once.

    Parameters
    ----------
    matrix : ((s00, s01), (s10, s11))
    offset : (d0, d1)
    n : int, >= 1
    """
    power = ((matrix[0][0], matrix[0][1], matrix[1][0], matrix[1][1]), (offset[0], offset[1]))
    result = None
    while n:
        if n & 1:
            result = power if result is None else _compose(result, power)
        n >>= 1
        if n:
            power = _compose(power, power)
    (s00, s01, s10, s11), d = result
    return ((s00, s01), (s10, s11)), d


def first_order_map(method, h: float, lam: float) -> tuple[float, float]:
    """``(a - 1, c)`` of one step ``X -> a X + c b`` on ``X' = lam X + b``: ``a - 1 = Psi lam``, ``c = Psi``."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # (as in second_order_map)
        increment = float(method.linear_increment(h, np.array([[lam]]))[0, 0])
    return increment * lam, increment


def second_order_map(method, h: float, kappa: float, gamma: float, m: float):
    """``(S, e)`` of one step ``z -> S z + e b`` on ``m p'' = b + kappa p + gamma v``, ``z = (p, v)``.

    With ``A = [[0, 1], [kappa/m, gamma/m]]`` and ``w = (0, b/m)``:
    ``S = I + Psi A``, ``e = Psi (0, 1/m)``.
    """
    A = np.array([[0.0, 1.0], [kappa / m, gamma / m]])
    # extreme coefficients overflow here; the interval's result is checked (not finite: refused),
    # so numpy's warning would only print into the host's stderr
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        increment = method.linear_increment(h, A)
        S = np.eye(2) + increment @ A
        e = increment @ np.array([0.0, 1.0 / m])
    return ((float(S[0, 0]), float(S[0, 1])), (float(S[1, 0]), float(S[1, 1]))), (float(e[0]), float(e[1]))


def _first_order_power(method, dt, n, lam):
    """``(a^n, a^n - 1, a - 1, c)`` of ``X -> a X + c b`` (OverflowError when ``a^n`` overflows).

    Both ``a^n`` and ``a^n - 1`` are kept, each accurate to round-off: the
    first for decay towards the fixed point, the second for slow change.
    """
    a_minus_1, c = first_order_map(method, dt, lam)
    if a_minus_1 > -1.0:
        exponent = n * math.log1p(a_minus_1)
        power, growth = math.exp(exponent), math.expm1(exponent)
    else:  # a <= 0: explicit Euler past h k = 1, oscillating
        power = (1.0 + a_minus_1) ** n
        growth = power - 1.0
    return power, growth, a_minus_1, c


def _diverged(*args):
    """The prepared interval of a map whose power overflows: never finite."""
    return None


_diverged.growth = math.inf


@lru_cache(maxsize=POWER_CACHE_SIZE)
def first_order_interval(method, dt: float, n: int, rates: tuple):
    """``n`` substeps of ``dt`` of ``method`` on ``X_i' = rates[i] X_i + b_i``, prepared once.

    Returns ``interval(values, inputs)``: the new values (a list of floats)
    from ``values`` and the inputs ``b`` (sequences of floats), or None when a
    value is not finite. The powers are computed here, once per argument
    combination, so a call is a few float operations per dof.
    ``interval.growth`` is the log of the largest growth of a passive mode's
    amplitude over the interval (see :mod:`integrator.stepping.guard`).
    """
    try:
        powers = tuple(_first_order_power(method, dt, n, lam) for lam in rates)
    except OverflowError:
        return _diverged
    growth = max((first_order_growth(a_minus_1, lam, n) for (_, _, a_minus_1, _), lam in zip(powers, rates)),
                 default=0.0)
    isfinite = math.isfinite

    def interval(values, inputs):
        new = []
        for value, b, (power, growth, a_minus_1, c) in zip(values, inputs, powers):
            if a_minus_1 == 0.0:  # lam = 0: the rate is constant
                value += n * c * b
            else:
                fixed_point = -c * b / a_minus_1
                if -0.5 < power < 0.5:  # mostly decayed: X* + a^n (X0 - X*)
                    value = fixed_point + power * (value - fixed_point)
                else:  # mostly kept: X0 + (a^n - 1)(X0 - X*)
                    value += growth * (value - fixed_point)
            if not isfinite(value):
                return None
            new.append(value)
        return new

    interval.growth = growth
    return interval


@lru_cache(maxsize=POWER_CACHE_SIZE)
def second_order_interval(method, dt: float, n: int, coefficients: tuple):
    """``n`` substeps of ``dt`` of ``method`` on ``m_i p_i'' = b_i + kappa_i p_i + gamma_i v_i``, prepared once.

    ``coefficients[i] = (kappa, gamma, m)``, ``m = None`` for a pinned dof
    (it does not move). Returns ``interval(positions, velocities, inputs)``:
    the new ``(positions, velocities)`` as lists of floats, or None when a
    value is not finite or a dof's energy ``m v^2 - kappa p^2`` overflows (finite
    velocities of 1e299 m/s square to infinity: no energy output, no check could
    follow); ``interval.growth`` as :func:`first_order_interval`'s.
    """
    powers = []
    growth = 0.0
    try:
        for kappa, gamma, mass in coefficients:
            if mass is None:
                powers.append(None)
                continue
            one_step = second_order_map(method, dt, kappa, gamma, mass)
            growth = max(growth, second_order_growth(one_step[0], kappa, gamma, n))
            ((s00, s01), (s10, s11)), (g0, g1) = affine_power(*one_step, n)
            powers.append((s00, s01, s10, s11, g0, g1, mass, kappa))
    except (OverflowError, ValueError):  # (ValueError: the log of a non-finite radius)
        return _diverged
    isfinite = math.isfinite

    def interval(positions, velocities, inputs):
        positions, velocities = list(positions), list(velocities)
        for dof, (b, powered) in enumerate(zip(inputs, powers)):
            if powered is None:
                continue
            s00, s01, s10, s11, g0, g1, mass, kappa = powered
            p, v = positions[dof], velocities[dof]
            p, v = s00 * p + s01 * v + b * g0, s10 * p + s11 * v + b * g1
            # (squared first, as the energy outputs square them; also false where p or v is not finite)
            if not isfinite(v * v * mass - p * p * kappa if kappa else v * v * mass + p):
                return None
            positions[dof], velocities[dof] = p, v
        return positions, velocities

    interval.growth = growth
    return interval


def advance_closed_form(dynamics, state, method, dt: float, n: int):
    """Advance a decoupled linear ``dynamics`` by ``n`` substeps of ``dt`` of ``method``.

    Returns the new state, or ``False`` when the result is not finite; raises
    :class:`StepFailure` when the interval grows a passive mode (not physical).
    """
    kind, coefficients, inputs = dynamics.decoupled_modes()
    prepare = first_order_interval if kind == "first" else second_order_interval
    interval = prepare(method, dt, n, tuple(coefficients))
    check_growth(interval, method, dt, n)
    if kind == "first":
        values = interval(state.tolist(), inputs)
        return False if values is None else np.array(values)
    moved = interval(state.x.tolist(), state.v.tolist(), inputs)
    if moved is None:
        return False
    return type(state)(np.array(moved[0]), np.array(moved[1]))


def check_growth(interval, method, dt: float, n: int) -> None:
    """Refuse a prepared interval that grows a passive mode by more than the guard allows (an overflowing
    one is left to the caller's finiteness check, which reports it as such)."""
    if interval is not _diverged and interval.growth > LOG_GROWTH_LIMIT:
        raise StepFailure(growth_message(method, interval.growth, n, dt))


def _matrix_power(matrix: np.ndarray, n: int) -> np.ndarray:
    result = None
    power = matrix
    while n:
        if n & 1:
            result = power if result is None else result @ power
        n >>= 1
        if n:
            power = power @ power
    return result


class PowerCache:
    """The powered one-step maps of a system's linear intervals, by the plan's key (the system's derived data)."""

    def __init__(self, system):
        self.small = system.ndof <= LTI_MAX_DOFS
        self.affine_powers: dict[tuple, np.ndarray] = {}

    def remember(self, key: tuple, powered: np.ndarray) -> None:
        if len(self.affine_powers) >= (LTI_CACHE_ENTRIES if self.small else LTI_CACHE_ENTRIES // 8):
            self.affine_powers.clear()
        self.affine_powers[key] = powered


def advance_linear_coupled(dynamics, state, method, plan):
    """The ``plan.substeps`` substeps of a linear time-invariant mass-spring scene at once (``LTI_POWER``).

    With constant Jacobians and the input held, a one-step method is an
    affine map of ``z = (x, v)``, affine in the dragging force ``b`` too:
    ``z -> S z + d + G b``. It is measured once, by stepping the basis states
    (``2 ndof + 1 + dim`` steps, with the plan's linear solve), raised to the
    ``n``-th power by repeated squaring of the augmented matrix, and kept in
    the system's :class:`PowerCache` under the plan's key. Each call then
    costs one dense matrix-vector product, whatever ``n``. Returns the new
    state, or ``False`` when it is not finite.
    """
    system = dynamics.system
    ndof, dt, n = system.ndof, plan.step, plan.substeps
    inputs = system.loaded_particles.size * system.scene.dim  # (the force on each loaded particle)
    cache = system.derived(PowerCache)
    powered = cache.affine_powers.get(plan.interval_key)
    if powered is None:
        size = 2 * ndof
        zero_input = dataclasses.replace(dynamics, drag=np.zeros(inputs))

        def step(z, dynamics_=zero_input):
            new = method.step(dynamics_, type(state)(z[:ndof].copy(), z[ndof:].copy()), dt, solver=plan.linear).state
            return new.flat()

        offset = step(np.zeros(size))
        augmented = np.zeros((size + 1 + inputs, size + 1 + inputs))
        for column in range(size):
            basis = np.zeros(size)
            basis[column] = 1.0
            augmented[:size, column] = step(basis) - offset
        augmented[:size, size] = offset
        for axis in range(inputs):
            unit = np.zeros(inputs)
            unit[axis] = 1.0
            augmented[:size, size + 1 + axis] = step(np.zeros(size), dataclasses.replace(dynamics, drag=unit)) - offset
        augmented[size:, size:] = np.eye(1 + inputs)
        with np.errstate(over="ignore", invalid="ignore"):  # an unstable method overflows: reported below
            powered = _matrix_power(augmented, n)[:size]
        cache.remember(plan.interval_key, powered)
    drag = np.zeros(inputs) if dynamics.drag is None else dynamics.drag
    with np.errstate(over="ignore", invalid="ignore"):
        z = powered @ np.concatenate([state.x, state.v, [1.0], drag])
    if not np.all(np.isfinite(z)):
        return False
    new = type(state)(z[:ndof], z[ndof:])
    # the interval as a whole, as a step (integrator.stepping.guard): a passive linear scene's energy cannot grow
    gain, scale = dynamics.energy_balance(state, new)
    if not gain <= ENERGY_GAIN_LIMIT * scale:
        raise StepFailure(energy_message(method, gain, scale, f"{n} substeps of {dt:g} s"))
    return new

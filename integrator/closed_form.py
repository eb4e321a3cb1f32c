"""Closed-form advance of decoupled linear systems: the cost does not grow with the substep count.

The particle on a line is two independent scalar equations (first order,
``X' = [fx, fy - k y]``) or two independent 2x2 systems (second order, one
per axis, ``m p'' = b + kappa p + gamma v``). With the input ``b`` held over a
communication step each is linear time-invariant, so every stepper here is an
affine map per substep and ``n`` substeps are that map's ``n``-th power:

* first order, ``X -> a X + c b``: ``X_n = X* + a^n (X0 - X*)`` with the fixed
  point ``X* = -b / lam`` (every consistent one-step method keeps the ODE's
  equilibrium on a linear problem); ``a^n - 1`` is computed as
  ``expm1(n log1p(a - 1))`` from an ``a - 1`` the stepper gives without
  cancellation, so tiny ``h lam`` loses no digits;
* second order, ``z -> S z + b e`` with ``z = (p, v)``: ``z_n = S^n z + b G_n``,
  ``G_n = (I + S + ... + S^(n-1)) e``, by repeated squaring (exact up to
  ~``log2 n`` ulps).

The powered maps depend on the step, the substep count and the coefficients,
not on the state or the input, so they are memoised (:func:`functools.lru_cache`,
keys are exactly their arguments: nothing to invalidate): a run with unchanged
parameters pays for the powers once. Plain Python floats throughout, no
numpy/scipy per-call overhead.

A dynamics object offers this path through ``decoupled_modes()``, returning
``("first", rates, inputs)`` with tuples ``rates[i] = lam``, ``inputs[i] = b``
(``X_i' = lam X_i + b``), or ``("second", coefficients, inputs)`` with
``coefficients[i] = (kappa, gamma, m)`` (``m = None`` for a pinned dof) and
``inputs[i] = b``; a stepper through ``first_order_map(h, lam) -> (a - 1, c)``
and ``second_order_map(h, kappa, gamma, m) -> (S, e)``. The coefficient tuples
are the cache keys, the inputs are not.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

#: Distinct (method, step, substeps, coefficients) combinations remembered.
POWER_CACHE_SIZE = 512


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


def _first_order_power(step_map, dt, n, lam):
    """``(a^n, a^n - 1, a - 1, c)`` of ``X -> a X + c b`` (OverflowError when ``a^n`` overflows).

    Both ``a^n`` and ``a^n - 1`` are kept, each accurate to round-off: the
    first for decay towards the fixed point, the second for slow change.
    """
    a_minus_1, c = step_map(dt, lam)
    if a_minus_1 > -1.0:
        exponent = n * math.log1p(a_minus_1)
        power, growth = math.exp(exponent), math.expm1(exponent)
    else:  # a <= 0: explicit Euler past h k = 1, oscillating
        power = (1.0 + a_minus_1) ** n
        growth = power - 1.0
    return power, growth, a_minus_1, c


@lru_cache(maxsize=POWER_CACHE_SIZE)
def _first_order_powers(step_map, dt, n, rates):
    return tuple(_first_order_power(step_map, dt, n, lam) for lam in rates)


@lru_cache(maxsize=POWER_CACHE_SIZE)
def _second_order_powers(step_map, dt, n, coefficients):
    powers = []
    for kappa, gamma, mass in coefficients:
        if mass is None:  # a pinned dof does not move
            powers.append(None)
            continue
        ((s00, s01), (s10, s11)), (g0, g1) = affine_power(*step_map(dt, kappa, gamma, mass), n)
        powers.append((s00, s01, s10, s11, g0, g1))
    return tuple(powers)


def advance_closed_form(dynamics, state, stepper, dt: float, n: int):
    """Advance a decoupled linear ``dynamics`` by ``n`` substeps of ``dt``.

    Returns the new state, ``None`` when the dynamics or the stepper do not
    offer the path, or ``False`` when the result is not finite.
    """
    modes = getattr(dynamics, "decoupled_modes", None)
    found = modes() if modes is not None else None
    if found is None:
        return None
    kind, coefficients, inputs = found
    isfinite = math.isfinite
    try:
        if kind == "first":
            step_map = getattr(stepper, "first_order_map", None)
            if step_map is None:
                return None
            new = state.copy()  # cheaper than building an array from a list
            for dof, (value, b, (power, growth, a_minus_1, c)) in enumerate(zip(
                    state.tolist(), inputs, _first_order_powers(step_map, dt, n, coefficients))):
                if a_minus_1 == 0.0:  # lam = 0: the rate is constant
                    value += n * c * b
                else:
                    fixed_point = -c * b / a_minus_1
                    if -0.5 < power < 0.5:  # mostly decayed: X* + a^n (X0 - X*)
                        value = fixed_point + power * (value - fixed_point)
                    else:  # mostly kept: X0 + (a^n - 1)(X0 - X*)
                        value += growth * (value - fixed_point)
                if not isfinite(value):
                    return False
                new[dof] = value
            return new
        step_map = getattr(stepper, "second_order_map", None)
        if step_map is None:
            return None
        positions, velocities = state.x.tolist(), state.v.tolist()
        for dof, (b, powered) in enumerate(zip(inputs, _second_order_powers(step_map, dt, n, coefficients))):
            if powered is None:
                continue
            s00, s01, s10, s11, g0, g1 = powered
            p, v = positions[dof], velocities[dof]
            p, v = s00 * p + s01 * v + b * g0, s10 * p + s11 * v + b * g1
            if not (isfinite(p) and isfinite(v)):
                return False
            positions[dof], velocities[dof] = p, v
    except OverflowError:
        return False
    return type(state)(np.array(positions), np.array(velocities))


#: Coupled linear scenes up to this many dofs advance by a dense matrix power;
#: the augmented matrix has 2 ndof + 1 + dim rows, squared log2(n) times.
LTI_MAX_DOFS = 64
#: Up to this many dofs they do so when a communication step has at least
#: LTI_MIN_SUBSTEPS substeps: building the power (2 ndof + 1 + dim probing steps
#: and about 2 log2(n) dense products of a 2 ndof + 4 matrix) then costs a few
#: communication steps of stepping, and every later one a single matrix-vector
#: product instead of n factorized solves (see the README for the measurement).
LTI_LARGE_MAX_DOFS = 384
LTI_MIN_SUBSTEPS = 32
#: Powered maps kept per system: (2 ndof + 4)^2 doubles each (4.8 MB at 384 dofs).
LTI_CACHE_ENTRIES = 32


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


def advance_linear_coupled(dynamics, state, stepper, dt: float, n: int):
    """``n`` substeps of a linear time-invariant mass-spring scene at once (small, or mid-size with many substeps).

    With constant Jacobians and the input held, any of the steppers is an
    affine map of ``z = (x, v)``, affine in the dragging force ``b`` too:
    ``z -> S z + d + G b``. It is measured once, by stepping the basis states
    (``2 ndof + 1 + dim`` steps, on the scene's own solve path), raised to the
    ``n``-th power by repeated squaring of the augmented matrix, and cached on
    the system (a new scene makes a new system, so nothing goes stale). Each
    call then costs one dense matrix-vector product, whatever ``n``.

    Returns ``None`` when the scene is not linear, too large for ``n`` substeps
    (see :data:`LTI_LARGE_MAX_DOFS`), or the dynamics are not a mass-spring system.
    """
    system = getattr(dynamics, "system", None)
    if system is None or not getattr(system, "linear", False):
        return None
    if system.ndof > LTI_MAX_DOFS and not (system.ndof <= LTI_LARGE_MAX_DOFS and n >= LTI_MIN_SUBSTEPS):
        return None
    ndof, dim = system.ndof, system.scene.dim
    key = (stepper.name, type(getattr(stepper, "solver", None)).__name__, dt, n)
    powered = system.affine_powers.get(key)
    if powered is None and ndof > LTI_MAX_DOFS and key not in system.affine_powers:
        # mid-size: built at the second interval with this (dt, n), so a host that varies its step never pays
        system.affine_powers[key] = None
        return None
    if powered is None:
        size = 2 * ndof
        zero_input = system.bind(np.zeros(dim))

        def step(z, dynamics_=zero_input):
            new, _ = stepper.step(dynamics_, type(state)(z[:ndof].copy(), z[ndof:].copy()), dt)
            return np.concatenate([new.x, new.v])

        offset = step(np.zeros(size))
        augmented = np.zeros((size + 1 + dim, size + 1 + dim))
        for column in range(size):
            basis = np.zeros(size)
            basis[column] = 1.0
            augmented[:size, column] = step(basis) - offset
        augmented[:size, size] = offset
        for axis in range(dim):
            unit = np.zeros(dim)
            unit[axis] = 1.0
            augmented[:size, size + 1 + axis] = step(np.zeros(size), system.bind(unit)) - offset
        augmented[size:, size:] = np.eye(1 + dim)
        if len(system.affine_powers) >= (LTI_CACHE_ENTRIES if ndof <= LTI_MAX_DOFS else LTI_CACHE_ENTRIES // 8):
            system.affine_powers.clear()
        with np.errstate(over="ignore", invalid="ignore"):  # an unstable method overflows: reported below
            powered = system.affine_powers[key] = _matrix_power(augmented, n)[:size]
    drag = np.zeros(dim) if dynamics.drag is None else dynamics.drag
    with np.errstate(over="ignore", invalid="ignore"):
        z = powered @ np.concatenate([state.x, state.v, [1.0], drag])
    if not np.all(np.isfinite(z)):
        return False
    return type(state)(z[:ndof], z[ndof:])

"""Closed-form advance of decoupled linear systems: ``n`` substeps for the price of ``log2 n``.

The particle on a line is two independent scalar equations (first order,
``X' = [fx, fy - k y]``) or two independent 2x2 systems (second order, one
per axis, ``m p'' = b + kappa p + gamma v``). With the input held over a
communication step each is linear time-invariant, so every stepper here is an
affine map ``z -> S z + d`` per substep and ``n`` substeps are the affine map
raised to the ``n``-th power, computed by repeated squaring of the augmented
matrix ``[[S, d], [0, 1]]``. This is the exact result of stepping ``n``
times (up to round-off, ~``log2 n`` ulps), without numpy/scipy per-call
overhead: plain Python floats, a few hundred nanoseconds per operation.

A dynamics object offers this path through ``decoupled_modes()``, returning
``("first", [(lam, b), ...])`` (``X_i' = lam X_i + b``) or
``("second", [(kappa, gamma, m, b), ...])`` (one entry per degree of freedom,
``m = None`` for a pinned one); a stepper
through ``first_order_map(h, lam, b)`` and ``second_order_map(h, kappa,
gamma, m, b)``. :func:`advance_closed_form` combines them.
"""

from __future__ import annotations

import numpy as np

Matrix = tuple  # row-major tuple of tuples of floats


def _matmul(a: Matrix, b: Matrix) -> Matrix:
    size = len(a)
    return tuple(
        tuple(sum(a[i][k] * b[k][j] for k in range(size)) for j in range(size)) for i in range(size)
    )


def affine_power(matrix: Matrix, offset: tuple, n: int) -> tuple[Matrix, tuple]:
    """``(S^n, (I + S + ... + S^(n-1)) d)``: ``n`` applications of ``z -> S z + d`` at once.

    Parameters
    ----------
    matrix : tuple of tuples, shape (m, m)
    offset : tuple, shape (m,)
    n : int, >= 1
    """
    m = len(matrix)
    augmented = tuple(tuple(matrix[i]) + (offset[i],) for i in range(m)) + (tuple([0.0] * m) + (1.0,),)
    result = None
    power = augmented
    while n:
        if n & 1:
            result = power if result is None else _matmul(result, power)
        n >>= 1
        if n:
            power = _matmul(power, power)
    return tuple(row[:m] for row in result[:m]), tuple(row[m] for row in result[:m])


def advance_scalar(a: float, c: float, z: float, n: int) -> float:
    """``n`` applications of ``z -> a z + c`` (first-order dof)."""
    (an,), (cn,) = affine_power(((a,),), (c,), n)
    return an[0] * z + cn


def advance_closed_form(dynamics, state, stepper, dt: float, n: int):
    """Advance a decoupled linear ``dynamics`` by ``n`` substeps of ``dt``; returns the new state.

    Returns ``None`` when the dynamics or the stepper do not offer the path.
    """
    modes = getattr(dynamics, "decoupled_modes", None)
    found = modes() if modes is not None else None
    if found is None:
        return None
    kind, coefficients = found
    if kind == "first":
        step_map = getattr(stepper, "first_order_map", None)
        if step_map is None:
            return None
        values = [float(v) for v in state]
        return np.array([advance_scalar(*step_map(dt, lam, b), value, n) for value, (lam, b) in zip(values, coefficients)])
    step_map = getattr(stepper, "second_order_map", None)
    if step_map is None:
        return None
    positions, velocities = [float(p) for p in state.x], [float(v) for v in state.v]
    for dof, (kappa, gamma, mass, b) in enumerate(coefficients):
        if mass is None:  # a pinned dof does not move
            continue
        matrix, offset = step_map(dt, kappa, gamma, mass, b)
        sn, dn = affine_power(matrix, offset, n)
        p, v = positions[dof], velocities[dof]
        positions[dof] = sn[0][0] * p + sn[0][1] * v + dn[0]
        velocities[dof] = sn[1][0] * p + sn[1][1] * v + dn[1]
    return type(state)(np.array(positions), np.array(velocities))

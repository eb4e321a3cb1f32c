"""First-order systems ``dX/dt = f(X)`` with a Jacobian ``df/dX``.

These are the slides' examples. A first-order system is any object with

* ``order = 1`` and ``size`` (the length of ``X``),
* ``rhs(X) -> ndarray, shape (size,)``,
* ``jacobian(X) -> scipy.sparse matrix or dense ndarray, shape (size, size)``
  (the small examples here return dense arrays: a 2 x 2 ``scipy.sparse.diags``
  costs about 190 us, two thirds of a step; a system of up to
  ``planner.DENSE_SIZE_LIMIT`` states is solved densely either way),
* optionally ``decoupled_modes()`` (see :mod:`integrator.stepping.closed_form`), for the
  closed-form path; a system without it is stepped;
* optionally ``energy_balance(before, after) -> (gain, scale)``: for a passive
  system, what a step created of a function the exact flow never increases
  (here the penalty energy less the work of the input), against the amount it
  moved; a step that creates too much is refused (:mod:`integrator.stepping.guard`).

Systems are immutable: an input (the dragging force) or a parameter change
makes a new, cheap object (a NamedTuple: built in a fraction of a microsecond,
which matters when an FMU builds one per communication step).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Decay(NamedTuple):
    """Scalar decay ``x' = -k x`` (the slides' and Dahlquist's test equation).

    Exact solution ``x(t) = x0 exp(-k t)``.
    """

    k: float
    order = 1
    size = 1

    def rhs(self, X: np.ndarray) -> np.ndarray:
        return -self.k * X

    def jacobian(self, X: np.ndarray):
        return np.array([[-self.k]])

    def decoupled_modes(self):
        """``X' = lam X + b`` per dof, for the closed-form path."""
        return "first", (-self.k,), (0.0,)

    def exact(self, X0: np.ndarray, t: float) -> np.ndarray:
        return X0 * np.exp(-self.k * t)

    def energy_balance(self, before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
        """``k x^2 / 2`` never grows along the exact decay (``k >= 0``)."""
        energy0, energy1 = 0.5 * self.k * float(before @ before), 0.5 * self.k * float(after @ after)
        return energy1 - energy0, energy0 + energy1


class ParticleOnLineFirstOrder(NamedTuple):
    """The slides' particle-on-line in first-order form, ``X = [x, y]``.

    ``X' = f(X) = [fx, fy - k y]``: the dragging force moves the particle
    directly and the penalty force ``-k y`` pulls it back onto the x-axis.
    ``df/dX = diag(0, -k)``.

    Exact solution: ``x(t) = x0 + fx t``,
    ``y(t) = fy/k + (y0 - fy/k) exp(-k t)`` (``y0 + fy t`` when ``k = 0``).
    """

    k: float
    fx: float = 0.0
    fy: float = 0.0
    order = 1
    size = 2

    def rate(self, y: float) -> tuple[float, float]:
        """``f(X)`` at a height ``y``, as Python floats (the FMU publishes it as the velocity)."""
        return self.fx, self.fy - self.k * y

    def rhs(self, X: np.ndarray) -> np.ndarray:
        return np.array(self.rate(X[1]))

    def jacobian(self, X: np.ndarray):
        return np.array([[0.0, 0.0], [0.0, -self.k]])

    def decoupled_modes(self):
        """``X' = lam X + b`` per dof, for the closed-form path: two independent scalar equations."""
        return "first", (0.0, -self.k), (self.fx, self.fy)

    def exact(self, X0: np.ndarray, t: float) -> np.ndarray:
        if self.k == 0:
            return np.array([X0[0] + self.fx * t, X0[1] + self.fy * t])
        equilibrium = self.fy / self.k
        return np.array([X0[0] + self.fx * t, equilibrium + (X0[1] - equilibrium) * np.exp(-self.k * t)])

    def energy_balance(self, before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
        """The penalty energy ``k y^2 / 2`` less the input's work ``f . dX``: a gradient flow's, it never grows
        along the exact motion (its rate is ``-(fx^2 + (fy - k y)^2)``)."""
        y0, y1 = float(before[1]), float(after[1])
        energy0, energy1 = 0.5 * self.k * y0 * y0, 0.5 * self.k * y1 * y1  # (inf past 1e154: ** raises instead)
        work_x, work_y = self.fx * float(after[0] - before[0]), self.fy * float(after[1] - before[1])
        return (energy1 - energy0) - (work_x + work_y), energy0 + energy1 + abs(work_x) + abs(work_y)

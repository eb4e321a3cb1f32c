"""Second-order stiff steppers: trapezoidal rule, L-stable SDIRK2 and BDF2; embedded error estimates.

All are *linearly implicit* and reuse the implicit Euler machinery: every
stage solves ``(I - tau J) K = F`` with the Jacobian ``J`` of the step's start,
for the state ``y`` (``X`` in first order, ``(x, v)`` in second order). For a
mass-spring system ``J = [[0, I], [M^-1 df/dx, M^-1 df/dv]]``, and
eliminating ``K_x = F_x + tau K_v`` leaves

    (M - tau df/dv - tau^2 df/dx) K_v = M F_v + tau df/dx F_x,

Baraff-Witkin's matrix at the step ``tau``: the same sparsity pattern, the
same solvers (direct, CG, a linear scene's factorization reused per ``tau``),
the same pinned-dof elimination. On linear problems every method here is its
exact implicit counterpart; on nonlinear ones it keeps its order because the
Jacobian is exact (Rosenbrock/W-method order conditions).

Methods (``z = h lambda`` on ``y' = lambda y``):

* :class:`Trapezoidal` -- ``(I - h/2 J) K = f(y0)``, ``y1 = y0 + h K``. Order 2,
  A-stable, ``R(z) = (1 + z/2) / (1 - z/2)``: ``|R| = 1`` on the imaginary axis,
  so an undamped linear oscillator keeps its energy exactly; not L-stable
  (``R -> -1``: very stiff components ring instead of decaying).
* :class:`SDIRK2` -- Alexander's two-stage, stiffly accurate SDIRK with
  ``gamma = 1 - 1/sqrt(2)``, stages linearized at ``y0``. Order 2, L-stable
  (``R -> 0``), with an embedded first-order solution for step-size control.
* :class:`BDF2` -- two-step backward differentiation, linearized at ``y_n``.
  Order 2, A- and L-stable; one solve per step. Its history is the previous
  substep within one :func:`~integrator.advance.advance` call; each call starts
  with one SDIRK2 step (the input may have changed), so it needs no state
  beyond the current one.

Embedded estimates (``step_with_error``), both of the local error of a
first-order companion, so the step-size controller's exponent is ``1/2``:

* implicit Euler: ``h/2 (f(y1) - f(y0))`` (the leading term ``h^2/2 y''``);
* SDIRK2: ``y1 - y_hat`` with ``y_hat = y0 + h K1``.

Each is filtered by ``(I - tau J)^-1`` (Shampine's device, as in RADAU5), which
keeps the estimate bounded on very stiff components that the method damps
correctly: unfiltered, it grows like ``h lambda`` and would force tiny steps.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from .mass_spring import SecondOrderState
from .steppers import (
    ImplicitStepper,
    StepStats,
    _solve,
    _velocity_correction,
)

#: Alexander's SDIRK2 diagonal: the root of gamma^2 - 2 gamma + 1/2 = 0 in (0, 1),
#: which makes the method L-stable and second order.
SDIRK2_GAMMA = 1.0 - math.sqrt(0.5)


class _FirstOrderStages:
    """Stage solves ``(I - tau J) K = F`` for ``X' = f(X)``, ``J`` from the step's start."""

    def __init__(self, solver, dynamics, X0):
        self.solver, self.dynamics = solver, dynamics
        self.start = X0
        self.jacobian = dynamics.jacobian(X0)
        self.linear_iterations = 0
        self.path = "explicit"
        self._matrices = {}

    def rate_at_start(self) -> np.ndarray:
        return self.dynamics.rhs(self.start)

    def rate(self, y: np.ndarray) -> np.ndarray:
        return self.dynamics.rhs(y)

    @staticmethod
    def weight(dy: np.ndarray) -> np.ndarray:
        return dy

    def solve(self, F: np.ndarray, tau: float) -> np.ndarray:
        A = self._matrices.get(tau)
        if A is None:
            A = self._matrices[tau] = sp.identity(F.shape[0], format="csr") - tau * self.jacobian
        result = _solve(self.solver, A, F, f"stage system (I - {tau:g} df/dX)")
        self.linear_iterations += result.iterations
        self.path = result.method
        return result.x

    @staticmethod
    def pack(X: np.ndarray) -> np.ndarray:
        return X

    @staticmethod
    def unpack(y: np.ndarray) -> np.ndarray:
        return y

    def stats(self) -> StepStats:
        return StepStats(self.linear_iterations, 0, self.path)


class _SecondOrderStages:
    """Stage solves for ``M x'' = f(x, v)`` on ``y = (x, v)``, in weighted form.

    A rate ``F = (F_x, F_v)`` is carried as ``W = (F_x, M F_v)`` (``f`` itself
    for the velocity part, no division by the mass), a stage ``K`` as
    ``(K_x, K_v)``.
    """

    def __init__(self, solver, dynamics, state):
        self.solver, self.dynamics = solver, dynamics
        self.ndof = state.x.shape[0]
        self.start = np.concatenate([state.x, state.v])
        self.evaluation = dynamics.evaluate(state.x, state.v)
        self.mass = dynamics.mass_per_dof
        self.linear_iterations = 0
        self.path = "explicit"

    def rate_at_start(self) -> np.ndarray:
        return np.concatenate([self.start[self.ndof:], self.evaluation.f])

    def rate(self, y: np.ndarray) -> np.ndarray:
        n = self.ndof
        return np.concatenate([y[n:], self.dynamics.evaluate(y[:n], y[n:]).f])

    def weight(self, dy: np.ndarray) -> np.ndarray:
        n = self.ndof
        return np.concatenate([dy[:n], self.mass * dy[n:]])

    def solve(self, W: np.ndarray, tau: float) -> np.ndarray:
        n = self.ndof
        rhs = W[n:] + tau * (self.evaluation.dfdx @ W[:n])
        Kv, stats = _velocity_correction(self.solver, self.dynamics, self.evaluation, rhs, tau)
        self.linear_iterations += stats.linear_iterations
        self.path = stats.solver
        return np.concatenate([W[:n] + tau * Kv, Kv])

    @staticmethod
    def pack(state: SecondOrderState) -> np.ndarray:
        return np.concatenate([state.x, state.v])

    def unpack(self, y: np.ndarray) -> SecondOrderState:
        return SecondOrderState(y[:self.ndof], y[self.ndof:])

    def stats(self) -> StepStats:
        return StepStats(self.linear_iterations, 0, self.path)


def stages_for(solver, dynamics, state):
    """The stage solver for ``dynamics`` (first or second order) at the step's start ``state``."""
    if dynamics.order == 1:
        return _FirstOrderStages(solver, dynamics, state)
    return _SecondOrderStages(solver, dynamics, state)


def _linear_map_2x2(h, kappa, gamma, m, tau, coupling):
    """The per-step affine map ``(S, e)`` of a linearly implicit method on ``m p'' = b + kappa p + gamma v``.

    With ``A = [[0, 1], [kappa/m, gamma/m]]``, ``Q = (I - tau A)^-1`` and
    ``Phi = h Q (I + coupling h A Q)`` the step is ``z1 = z0 + Phi (A z0 + e b)``:
    ``S = I + Phi A``, ``e_1 = Phi (0, 1/m)``. ``coupling = 0`` is a one-stage
    method (``tau = h``: implicit Euler, ``h/2``: trapezoidal), ``gamma (1 - gamma)``
    with ``tau = gamma h`` is SDIRK2.
    """
    a10, a11 = kappa / m, gamma / m
    det = 1.0 - tau * a11 - tau * tau * a10
    q00, q01, q10, q11 = (1.0 - tau * a11) / det, tau / det, tau * a10 / det, 1.0 / det
    # A Q
    aq00, aq01 = q10, q11
    aq10, aq11 = a10 * q00 + a11 * q10, a10 * q01 + a11 * q11
    c = coupling * h
    b00, b01, b10, b11 = 1.0 + c * aq00, c * aq01, c * aq10, 1.0 + c * aq11
    p00, p01 = h * (q00 * b00 + q01 * b10), h * (q00 * b01 + q01 * b11)
    p10, p11 = h * (q10 * b00 + q11 * b10), h * (q10 * b01 + q11 * b11)
    # S = I + Phi A, A = [[0, 1], [a10, a11]]
    S = ((1.0 + p01 * a10, p00 + p01 * a11), (p11 * a10, 1.0 + p10 + p11 * a11))
    return S, (p01 / m, p11 / m)


class Trapezoidal(ImplicitStepper):
    """The trapezoidal rule, linearized: ``(I - h/2 J) K = f(y0)``, ``y1 = y0 + h K``.

    Order 2. A-stable, not L-stable; ``|R(i w h)| = 1``, so undamped linear
    oscillators keep their energy exactly at any step (the energy-conserving
    choice); very stiff components ring (``R -> -1``) instead of decaying.
    One linear solve per step.
    """

    name = "trapezoidal"
    order = 2
    stability = "A-stable (|R| = 1 on the imaginary axis: no numerical damping), not L-stable"

    def step(self, dynamics, state, h):
        stages = stages_for(self.solver, dynamics, state)
        K = stages.solve(stages.rate_at_start(), 0.5 * h)
        return stages.unpack(stages.pack(state) + h * K), stages.stats()

    @staticmethod
    def first_order_map(h, lam):
        denominator = 1.0 - 0.5 * h * lam
        return h * lam / denominator, h / denominator

    @staticmethod
    def second_order_map(h, kappa, gamma, m):
        return _linear_map_2x2(h, kappa, gamma, m, 0.5 * h, 0.0)


class SDIRK2(ImplicitStepper):
    """Alexander's L-stable two-stage SDIRK, ``gamma = 1 - 1/sqrt(2)``, stages linearized at ``y0``.

    ``(I - gamma h J) K1 = f(y0)``; ``(I - gamma h J) K2 = f(y0 + (1 - gamma) h K1)``;
    ``y1 = y0 + h ((1 - gamma) K1 + gamma K2)``. Order 2 (the linearization
    meets the Rosenbrock order-2 condition ``b2 alpha21 = 1/2 - gamma``
    exactly because ``gamma^2 - 2 gamma + 1/2 = 0``), L-stable:
    ``R(z) = (1 + (1 - 2 gamma) z) / (1 - gamma z)^2 -> 0``. Two linear solves
    with one matrix per step; a third, with the same matrix, filters the
    embedded error estimate for adaptive stepping.
    """

    name = "sdirk2"
    order = 2
    stability = "L-stable (A-stable, R(z) -> 0 as z -> -inf)"

    def _stages(self, dynamics, state, h):
        """The stage solver, both stages and the new state ``y1`` (flat)."""
        g = SDIRK2_GAMMA
        stages = stages_for(self.solver, dynamics, state)
        y0 = stages.pack(state)
        K1 = stages.solve(stages.rate_at_start(), g * h)
        K2 = stages.solve(stages.rate(y0 + (1.0 - g) * h * K1), g * h)
        return stages, K1, K2, y0 + h * ((1.0 - g) * K1 + g * K2)

    def step(self, dynamics, state, h):
        stages, _, _, y1 = self._stages(dynamics, state, h)
        return stages.unpack(y1), stages.stats()

    def step_with_error(self, dynamics, state, h):
        """``(new_state, stats, error)``: the step and its filtered local error estimate (flat, like ``pack``)."""
        stages, K1, K2, y1 = self._stages(dynamics, state, h)
        g = SDIRK2_GAMMA
        error = stages.solve(stages.weight(g * h * (K2 - K1)), g * h)
        return stages.unpack(y1), stages.stats(), error

    @staticmethod
    def first_order_map(h, lam):
        g = SDIRK2_GAMMA
        q = 1.0 / (1.0 - g * h * lam)
        phi = h * q * (1.0 + g * (1.0 - g) * h * lam * q)
        return lam * phi, phi

    @staticmethod
    def second_order_map(h, kappa, gamma, m):
        g = SDIRK2_GAMMA
        return _linear_map_2x2(h, kappa, gamma, m, g * h, g * (1.0 - g))


class BDF2(ImplicitStepper):
    """Two-step BDF, linearized at ``y_n``: ``3/2 y_{n+1} - 2 y_n + 1/2 y_{n-1} = h f(y_{n+1})``.

    With ``y_{n+1} = y_n + (2h/3) K``: ``(I - 2h/3 J) K = f(y_n) + (y_n - y_{n-1}) / (2h)``.
    Order 2, A- and L-stable (both roots of the characteristic polynomial
    go to 0 as ``h lambda -> -inf``); one linear solve per step. Constant
    steps only: :func:`~integrator.advance.advance` hands it the previous
    substep of the same call; without one (the first substep of a call)
    it takes an SDIRK2 step, which keeps the global order 2.
    """

    name = "bdf2"
    order = 2
    stability = "A- and L-stable (constant step)"
    history_length = 1

    def __init__(self, solver=None):
        super().__init__(solver)
        self._startup = SDIRK2(self.solver)

    def step(self, dynamics, state, h, previous=None):
        if previous is None:
            return self._startup.step(dynamics, state, h)
        stages = stages_for(self.solver, dynamics, state)
        y_n = stages.pack(state)
        F = stages.rate_at_start() + stages.weight((y_n - stages.pack(previous)) / (2.0 * h))
        tau = 2.0 * h / 3.0
        return stages.unpack(y_n + tau * stages.solve(F, tau)), stages.stats()


def implicit_euler_with_error(solver, dynamics, state, h):
    """Linearized implicit Euler and its filtered error estimate ``(I - hJ)^-1 h/2 (f(y1) - f(y0))``."""
    stages = stages_for(solver, dynamics, state)
    W0 = stages.rate_at_start()
    y1 = stages.pack(state) + h * stages.solve(W0, h)
    error = stages.solve(0.5 * h * (stages.rate(y1) - W0), h)
    return stages.unpack(y1), stages.stats(), error

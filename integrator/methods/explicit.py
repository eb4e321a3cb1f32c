"""The explicit methods to compare against: forward Euler and semi-implicit (symplectic) Euler."""

from __future__ import annotations

import math

import numpy as np

from ..model.state import SecondOrderState
from .base import Method, StepResult, StepStats, free_acceleration


class ExplicitEuler(Method):
    """Forward Euler, ``X1 = X0 + h f(X0)``; second order: ``x1 = x0 + h v0``,
    ``v1 = v0 + h M^-1 f(x0, v0)``.

    Order 1. Stable where ``|1 + h lambda| <= 1``: for ``x' = -k x``,
    ``h k <= 2`` (it oscillates for ``1 < h k <= 2`` and explodes beyond);
    for an undamped oscillator it is unstable at every step size (energy grows
    by ``1 + h^2 w^2`` per step); with damping ratio ``zeta < 1`` it needs
    ``h w <= 2 zeta``.
    """

    name = "explicit_euler"
    order = 1
    explicit = True
    a_stable = False
    stability = "h k <= 2 (first order); unstable for undamped oscillators"
    compiled = True

    symplectic = False

    def compiled_interval(self, kernels, scene, layout):
        call = kernels.explicit_fixed.prepared(scene=scene, symplectic=self.symplectic)

        def run(y, steps, h, drag):
            status, done = call(y, steps, h, drag)
            return status, done, 0, False
        return run

    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        if dynamics.order == 1:
            return StepResult(state + h * dynamics.rhs(state), StepStats())
        dv = free_acceleration(dynamics, dynamics.forces(state.x, state.v)) * h
        return StepResult(SecondOrderState(state.x + h * state.v, state.v + dv), StepStats())

    def linear_increment(self, h, A):
        return h * np.eye(np.asarray(A).shape[0])

    def stable_step_limit(self, order, rate, damping_ratio=0.0):
        if rate == 0:
            return math.inf
        if order == 1:
            return 2.0 / rate
        # Eigenvalues -w (zeta -+ sqrt(zeta^2 - 1)); |1 + h lambda| <= 1 gives
        # h <= 2 zeta / w when underdamped, 2 / |lambda_max| when overdamped.
        if damping_ratio < 1:
            return 2.0 * damping_ratio / rate
        return 2.0 / (rate * (damping_ratio + math.sqrt(damping_ratio**2 - 1.0)))


class SymplecticEuler(ExplicitEuler):
    """Semi-implicit (symplectic) Euler: ``v1 = v0 + h M^-1 f(x0, v0)``, ``x1 = x0 + h v1``.

    Order 1, second-order systems only. Explicit (no linear solve) and
    symplectic: for an undamped oscillator it is stable for ``h w <= 2`` and
    keeps a modified energy bounded instead of drifting.
    """

    name = "symplectic_euler"
    order = 1
    explicit = True
    a_stable = False
    systems = (2,)
    stability = "h w <= 2 for x'' = -w^2 x (second-order systems only)"
    symplectic = True  # the kernel's variant (compiled_interval is ExplicitEuler's)

    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        self.check_system(dynamics)
        v1 = state.v + h * free_acceleration(dynamics, dynamics.forces(state.x, state.v))
        return StepResult(SecondOrderState(state.x + h * v1, v1), StepStats())

    def linear_increment(self, h, A):
        # y = (x, v), A y + w = (v0, a0): v1 = v0 + h a0, x1 = x0 + h v0 + h^2 a0
        n = np.asarray(A).shape[0] // 2
        identity = np.eye(n)
        return np.block([[h * identity, h * h * identity], [np.zeros((n, n)), h * identity]])

    def stability_function(self, z):
        raise TypeError("symplectic Euler is a partitioned method: it has no stability function on y' = lambda y; "
                        "see its 2x2 map on the oscillator (linear_increment)")

    def stable_step_limit(self, order, rate, damping_ratio=0.0):
        # The undamped bound; damping moves it only slightly for small zeta.
        return 2.0 / rate if rate > 0 else math.inf

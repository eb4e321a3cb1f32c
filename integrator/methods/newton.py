"""Implicit Euler solved to a tolerance by Newton's method, each iteration one solve of the core."""

from __future__ import annotations

import numpy as np

from ..errors import StepFailure
from .core import FirstOrderLinearization, newton_iteration
from ..model.state import SecondOrderState
from .base import StepResult
from .implicit_euler import LinearizedImplicitEuler

#: Maximum number of Newton iterations of the fully implicit Euler step.
NEWTON_MAXITER = 20
#: Newton stops when every correction satisfies |dz| <= tol * (1 + |z|).
NEWTON_TOL = 1e-10


class NewtonImplicitEuler(LinearizedImplicitEuler):
    """Implicit Euler solved to a tolerance by Newton's method.

    First order: ``X1 = X0 + h f(X1)``. Second order: ``x1 = x0 + h v1``,
    ``M (v1 - v0) = h f(x1, v1)``. The first Newton iteration, started from
    ``(x0, v0)``, is exactly :class:`LinearizedImplicitEuler`; later ones
    re-linearize at the new iterate, so nonlinear springs are solved to
    ``tol`` instead of to first order in ``h``. On linear problems it is the
    linearized step (same linear map).

    Order 1; A- and L-stable. A step whose iteration does not converge within
    ``max_iterations`` raises :class:`StepFailure`: the state is never
    returned half-converged. No error estimate.
    """

    name = "implicit_euler_newton"
    error_order = None
    compiled = False  # a Newton iteration per step: the numpy path
    linearized = False  # (it solves the nonlinear equations: the linearization check does not apply)
    stability = "unconditionally stable (A- and L-stable); fails loudly if Newton does not converge"

    def __init__(self, *, tol: float = NEWTON_TOL, max_iterations: int = NEWTON_MAXITER):
        self.tol = tol
        self.max_iterations = max_iterations

    def parameters(self):
        return (self.tol, self.max_iterations)

    def _converged(self, correction, value) -> bool:
        return bool(np.all(np.abs(correction) <= self.tol * (1.0 + np.abs(value))))

    def _not_converged(self, h, linear_iterations):
        return StepFailure(
            f"Newton iteration of implicit Euler did not converge in {self.max_iterations} iterations "
            f"(step h = {h:g}); reduce `h`.",
            linear_iterations=linear_iterations, newton_iterations=self.max_iterations,
        )

    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        if dynamics.order == 1:
            return self._first_order(dynamics, state, h, solver)
        return self._second_order(dynamics, state, h, solver)

    def _first_order(self, dynamics, X0, h, solver):
        X = X0.copy()
        linear_iterations = 0
        for iteration in range(1, self.max_iterations + 1):
            lin = FirstOrderLinearization(dynamics, X, solver)
            residual = X - X0 - h * lin.rate0
            try:
                correction = lin.solve(-residual, h)
            finally:
                linear_iterations += lin.linear_iterations
            X = X + correction
            if not np.all(np.isfinite(X)):
                break
            if self._converged(correction, X):
                return StepResult(X, lin.stats(linear_iterations=linear_iterations, newton_iterations=iteration))
        raise self._not_converged(h, linear_iterations)

    def _second_order(self, dynamics, state, h, solver):
        dx = np.zeros_like(state.x)
        dv = np.zeros_like(state.v)
        linear_iterations = 0
        for iteration in range(1, self.max_iterations + 1):
            try:
                dx, dv, ddv, lin = newton_iteration(dynamics, state, dx, dv, h, solver)
            except StepFailure as failure:
                raise StepFailure(failure.message, linear_iterations=linear_iterations + failure.linear_iterations,
                                  newton_iterations=iteration) from None
            linear_iterations += lin.linear_iterations
            if not (np.all(np.isfinite(dv)) and np.all(np.isfinite(dx))):
                break
            if self._converged(ddv, state.v + dv):
                return StepResult(SecondOrderState(state.x + dx, state.v + dv),
                                  lin.stats(linear_iterations=linear_iterations, newton_iterations=iteration))
        raise self._not_converged(h, linear_iterations)


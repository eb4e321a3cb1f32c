"""Time steppers for first-order (``X' = f(X)``) and second-order (``M x'' = f(x, v)``) systems.

Each stepper is a small class stating its order and stability; ``step``
returns a new state and never modifies the one it was given, so a failed step
(:class:`~integrator.errors.StepFailure`) leaves the caller's state intact.

Contract of a stepper (what a subclass implements):

1. ``name``, ``order`` (global order of accuracy) and ``stability`` (one line).
2. ``step_first_order(dynamics, X, h) -> (X_new, StepStats)`` and/or
   ``step_second_order(dynamics, state, h) -> (state_new, StepStats)``.
3. ``stable_step_limit(order, rate, damping_ratio=0)``: the largest stable
   step for the linear test problem whose fastest rate is ``rate`` (``k`` in
   ``x' = -k x`` for first order; ``w`` in ``x'' = -w^2 x - 2 zeta w x'`` for
   second order, ``zeta`` the damping ratio); ``inf`` for unconditionally
   stable methods.

Optional: ``step_with_error(dynamics, state, h) -> (state_new, StepStats, error)``
(an embedded error estimate: the method can step adaptively), and
``history_length > 0`` with ``step(dynamics, state, h, previous)`` for
multistep methods. :mod:`integrator.stiff_steppers` has the second-order ones.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from .errors import StepFailure
from .linear_solvers import DENSE_SIZE_LIMIT, DirectSolver
from .mass_spring import SecondOrderState

#: Maximum number of Newton iterations of the fully implicit Euler step.
NEWTON_MAXITER = 20
#: Newton stops when every correction satisfies |dz| <= tol * (1 + |z|).
NEWTON_TOL = 1e-10


class StepStats(NamedTuple):
    """Work done by one step, and the linear-solve path it took.

    ``solver``: ``"explicit"`` (no solve), ``"dense"``, ``"banded"``, ``"sparse_lu"``,
    ``"cg"``, ``"cg_amg"``, ``"factorized_once"`` (a linear scene's constant
    matrix, factorized at its first step and reused), or ``"at_rest"`` (the
    right-hand side is exactly zero: a scene at rest in equilibrium, nothing
    to solve).
    """

    linear_iterations: int = 0
    newton_iterations: int = 0
    solver: str = "explicit"


class Stepper:
    """Base class; see the module docstring for the contract."""

    name: str = ""
    order: int = 0
    stability: str = ""
    #: Earlier states a step needs (multistep methods; ``advance`` passes them as ``previous``).
    history_length: int = 0

    def step(self, dynamics, state, h: float):
        if dynamics.order == 1:
            return self.step_first_order(dynamics, state, h)
        return self.step_second_order(dynamics, state, h)

    def step_first_order(self, dynamics, X: np.ndarray, h: float):
        raise StepFailure(f"method {self.name!r} is only defined for second-order systems (order = 2).")

    def step_second_order(self, dynamics, state: SecondOrderState, h: float):
        raise StepFailure(f"method {self.name!r} is only defined for first-order systems (order = 1).")

    def stable_step_limit(self, order: int, rate: float, damping_ratio: float = 0.0) -> float:
        return math.inf

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def _solve(solver, A, b, what: str, *, newton_iterations: int = 0):
    result = solver.solve(A, b)
    if not result.converged:
        raise StepFailure(
            f"linear solve of the {what} failed: {result.describe()}",
            linear_iterations=result.iterations,
            newton_iterations=newton_iterations,
        )
    return result


def _restricted(matrix, free: np.ndarray, ndof: int):
    """``matrix`` restricted to the free dofs (pinned rows/columns eliminated)."""
    if free.shape[0] == ndof:
        return matrix
    return matrix[free][:, free]


class ImplicitStepper(Stepper):
    """A stepper that solves linear systems: it takes a linear solver (default :class:`DirectSolver`)."""

    def __init__(self, solver=None):
        self.solver = solver if solver is not None else DirectSolver()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(solver={type(self.solver).__name__})"


class ExplicitEuler(Stepper):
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
    stability = "h k <= 2 (first order); unstable for undamped oscillators"

    def step_first_order(self, dynamics, X, h):
        return X + h * dynamics.rhs(X), StepStats()

    def step_second_order(self, dynamics, state, h):
        evaluation = dynamics.evaluate(state.x, state.v)
        dv = _free_acceleration(dynamics, evaluation.f) * h
        return SecondOrderState(state.x + h * state.v, state.v + dv), StepStats()

    @staticmethod
    def first_order_map(h, lam):
        # X1 = X0 + h (lam X0 + b) = a X0 + c b:  (a - 1, c)
        return h * lam, h

    @staticmethod
    def second_order_map(h, kappa, gamma, m):
        # p1 = p + h v;  v1 = v + h (b + kappa p + gamma v) / m
        return ((1.0, h), (h * kappa / m, 1.0 + h * gamma / m)), (0.0, h / m)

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


def _free_acceleration(dynamics, f: np.ndarray) -> np.ndarray:
    """``M^-1 f`` with zero acceleration on pinned dofs."""
    acceleration = np.zeros_like(f)
    free = dynamics.free_dofs
    acceleration[free] = f[free] / dynamics.mass_per_dof[free]
    return acceleration


class SymplecticEuler(Stepper):
    """Semi-implicit (symplectic) Euler: ``v1 = v0 + h M^-1 f(x0, v0)``, ``x1 = x0 + h v1``.

    Order 1, second-order systems only. Explicit (no linear solve) and
    symplectic: for an undamped oscillator it is stable for ``h w <= 2`` and
    keeps a modified energy bounded instead of drifting.
    """

    name = "symplectic_euler"
    order = 1
    stability = "h w <= 2 for x'' = -w^2 x (second-order systems only)"

    def step_second_order(self, dynamics, state, h):
        evaluation = dynamics.evaluate(state.x, state.v)
        v1 = state.v + h * _free_acceleration(dynamics, evaluation.f)
        return SecondOrderState(state.x + h * v1, v1), StepStats()

    @staticmethod
    def second_order_map(h, kappa, gamma, m):
        # v1 = v + h (b + kappa p + gamma v) / m;  p1 = p + h v1
        a_p, a_v, a_b = h * kappa / m, 1.0 + h * gamma / m, h / m
        return ((1.0 + h * a_p, h * a_v), (a_p, a_v)), (h * a_b, a_b)

    def stable_step_limit(self, order, rate, damping_ratio=0.0):
        # The undamped bound; damping moves it only slightly for small zeta.
        return 2.0 / rate if rate > 0 else math.inf


def _implicit_first_order_map(h, lam):
    # X1 = X0 + h (lam X1 + b) = a X0 + c b with a = 1 / (1 - h lam):  (a - 1, c), a - 1 without cancellation
    denominator = 1.0 - h * lam
    return h * lam / denominator, h / denominator


def _implicit_second_order_map(h, kappa, gamma, m):
    # (m - h gamma - h^2 kappa) dv = h (b + kappa p + (gamma + h kappa) v); v1 = v + dv; p1 = p + h v1
    a = m - h * gamma - h * h * kappa
    v_p, v_v, v_b = h * kappa / a, 1.0 + h * (gamma + h * kappa) / a, h / a
    return ((1.0 + h * v_p, h * v_v), (v_p, v_v)), (h * v_b, v_b)


class LinearizedImplicitEuler(ImplicitStepper):
    """Linearized implicit Euler (the slides' method; Baraff-Witkin for second order).

    First order: ``(I - h df/dX) dX = h f(X0)``, ``X1 = X0 + dX``.

    Second order, velocity form: ``(M - h df/dv - h^2 df/dx) dv = h (f0 + h df/dx v0)``,
    ``v1 = v0 + dv``, ``x1 = x0 + h v1``.

    Order 1; exact implicit Euler for linear systems. A-stable and L-stable
    for linear problems (``x' = -k x`` gives ``x0 / (1 + h k)`` at any ``h``);
    one linear solve per step.
    """

    name = "implicit_euler"
    order = 1
    stability = "unconditionally stable (A- and L-stable on linear problems)"

    def step_first_order(self, dynamics, X, h):
        jacobian = dynamics.jacobian(X)
        A = sp.identity(X.shape[0], format="csr") - h * jacobian
        result = _solve(self.solver, A, h * dynamics.rhs(X), "implicit Euler system (I - h df/dX)")
        return X + result.x, StepStats(result.iterations, 0, result.method)

    def step_second_order(self, dynamics, state, h):
        evaluation = dynamics.evaluate(state.x, state.v)
        rhs = h * (evaluation.f + h * (evaluation.dfdx @ state.v))
        dv, stats = _velocity_correction(self.solver, dynamics, evaluation, rhs, h)
        v1 = state.v + dv
        return SecondOrderState(state.x + h * v1, v1), stats

    # On linear problems the linearized step is exact implicit Euler (closed_form uses these).
    first_order_map = staticmethod(_implicit_first_order_map)
    second_order_map = staticmethod(_implicit_second_order_map)

    def step_with_error(self, dynamics, state, h):
        """The step with its embedded error estimate, for adaptive stepping (see :mod:`integrator.stiff_steppers`)."""
        # stiff_steppers builds on this module; the package imports it eagerly, so this
        # resolves from sys.modules (no file access, which matters inside an FMU).
        from .stiff_steppers import implicit_euler_with_error

        return implicit_euler_with_error(self.solver, dynamics, state, h)


def _velocity_correction(solver, dynamics, evaluation, rhs, h, newton_iterations: int = 0):
    """Solve ``(M - h df/dv - h^2 df/dx) dv = rhs`` on the free dofs.

    A linear scene's matrix does not change: with the direct solver it is
    factorized once per step size and the factors are reused. Otherwise the
    matrix is formed on the system's fixed sparsity pattern when it has one,
    by sparse arithmetic when not.
    """
    ndof = rhs.shape[0]
    free = dynamics.free_dofs
    if not rhs[free].any():
        # at rest in equilibrium with the input unchanged: the step is the identity
        return np.zeros(ndof), StepStats(0, newton_iterations, "at_rest")
    if getattr(dynamics, "linear", False) and getattr(solver, "reuses_factorizations", False) and free.size > DENSE_SIZE_LIMIT:
        dv = np.zeros(ndof)
        dv[free] = dynamics.factorized_system(evaluation, h).solve(rhs[free])
        if not np.all(np.isfinite(dv)):
            raise StepFailure("the factorized implicit Euler system gave a non-finite velocity change",
                              newton_iterations=newton_iterations)
        return dv, StepStats(0, newton_iterations, "factorized_once")
    if hasattr(dynamics, "free_system_matrix"):
        A = dynamics.free_system_matrix(evaluation, h)
    else:
        A = _restricted(sp.diags(dynamics.mass_per_dof) - h * evaluation.dfdv - (h * h) * evaluation.dfdx, free, ndof)
    result = _solve(solver, A, rhs[free], "implicit Euler system (M - h df/dv - h^2 df/dx)",
                    newton_iterations=newton_iterations)
    dv = np.zeros(ndof)
    dv[free] = result.x
    return dv, StepStats(result.iterations, newton_iterations, result.method)


class NewtonImplicitEuler(ImplicitStepper):
    """Implicit Euler solved to a tolerance by Newton's method.

    First order: ``X1 = X0 + h f(X1)``. Second order: ``x1 = x0 + h v1``,
    ``M (v1 - v0) = h f(x1, v1)``. The first Newton iteration, started from
    ``(x0, v0)``, is exactly :class:`LinearizedImplicitEuler`; later ones
    re-evaluate the force and Jacobians at the new iterate, so nonlinear
    springs are solved to ``tol`` instead of to first order in ``h``.

    Order 1; A- and L-stable. A step whose iteration does not converge within
    ``max_iterations`` raises :class:`StepFailure`: the state is never
    returned half-converged.
    """

    name = "implicit_euler_newton"
    order = 1
    stability = "unconditionally stable (A- and L-stable); fails loudly if Newton does not converge"

    def __init__(self, solver=None, *, tol: float = NEWTON_TOL, max_iterations: int = NEWTON_MAXITER):
        super().__init__(solver)
        self.tol = tol
        self.max_iterations = max_iterations

    # Newton converges in one iteration on linear problems: the same maps as the linearized step.
    first_order_map = staticmethod(_implicit_first_order_map)
    second_order_map = staticmethod(_implicit_second_order_map)

    def _converged(self, correction, value) -> bool:
        return bool(np.all(np.abs(correction) <= self.tol * (1.0 + np.abs(value))))

    def step_first_order(self, dynamics, X0, h):
        n = X0.shape[0]
        identity = sp.identity(n, format="csr")
        X = X0.copy()
        linear_iterations = 0
        for iteration in range(1, self.max_iterations + 1):
            residual = X - X0 - h * dynamics.rhs(X)
            A = identity - h * dynamics.jacobian(X)
            result = _solve(self.solver, A, -residual, "Newton system (I - h df/dX)", newton_iterations=iteration)
            linear_iterations += result.iterations
            X = X + result.x
            if not np.all(np.isfinite(X)):
                break
            if self._converged(result.x, X):
                return X, StepStats(linear_iterations, iteration, result.method)
        raise StepFailure(
            f"Newton iteration of implicit Euler did not converge in {self.max_iterations} iterations "
            f"(step h = {h:g}); reduce `h`.",
            linear_iterations=linear_iterations, newton_iterations=self.max_iterations,
        )

    def step_second_order(self, dynamics, state, h):
        # Unknowns (dx, dv) with residuals R1 = dx - h (v0 + dv) and
        # R2 = M dv - h f(x0 + dx, v0 + dv). Eliminating dx from the Newton
        # system leaves (M - h df/dv - h^2 df/dx) ddv = -R2 - h df/dx R1.
        # Starting from (0, 0), R1 = -h v0 and this is the Baraff-Witkin step.
        x0, v0 = state.x, state.v
        mass = dynamics.mass_per_dof
        dx = np.zeros_like(x0)
        dv = np.zeros_like(v0)
        linear_iterations = 0
        for iteration in range(1, self.max_iterations + 1):
            evaluation = dynamics.evaluate(x0 + dx, v0 + dv)
            r1 = dx - h * (v0 + dv)
            r2 = mass * dv - h * evaluation.f
            rhs = -r2 - h * (evaluation.dfdx @ r1)
            ddv, stats = _velocity_correction(self.solver, dynamics, evaluation, rhs, h, iteration)
            linear_iterations += stats.linear_iterations
            dv = dv + ddv
            dx = h * (v0 + dv)
            if not (np.all(np.isfinite(dv)) and np.all(np.isfinite(dx))):
                break
            if self._converged(ddv, v0 + dv):
                return SecondOrderState(x0 + dx, v0 + dv), StepStats(linear_iterations, iteration, stats.solver)
        raise StepFailure(
            f"Newton iteration of implicit Euler did not converge in {self.max_iterations} iterations "
            f"(step h = {h:g}); reduce `h`.",
            linear_iterations=linear_iterations, newton_iterations=self.max_iterations,
        )

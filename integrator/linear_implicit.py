"""The linearly implicit core: stage solves ``(I - tau J) K = F`` at a frozen Jacobian.

Every implicit method here (Baraff's linearized implicit Euler, the
Rosenbrock tableaus, BDF2, the extrapolated Euler, the Newton iteration)
is a sequence of such solves with ``J`` the Jacobian at a state the method
chose, for the state ``y``: ``X`` for a first-order system ``X' = f(X)``,
``(x, v)`` for a mass-spring system ``M x'' = f(x, v)``, where

    J = [[0, I], [M^-1 df/dx, M^-1 df/dv]].

Eliminating ``K_x = F_x + tau K_v`` from ``(I - tau J) K = F`` leaves

    (M - tau df/dv - tau^2 df/dx) K_v = M F_v + tau df/dx F_x,

Baraff-Witkin's matrix at the step ``tau``, solved on the free dofs only
(pinned particles are eliminated, their ``K`` is zero). So a rate travels
*weighted*, ``W = (F_x, M F_v)``: its velocity part is a force, nothing is
divided by the mass; :meth:`Linearization.weight` turns an increment into
that form.

A :class:`Linearization` is made once per step (or macro step) by
:func:`linearize`; it evaluates the force and both Jacobians once, then
factorizes the matrix once per distinct ``tau`` (a Rosenbrock step's stages
share one, an extrapolation row its substeps) on the path the planner gives
(:mod:`integrator.planner`). A linear scene's constant matrix is factorized
once per ``tau`` for the whole run (the planner's cache).

A failed solve raises :class:`~integrator.errors.StepFailure`; nothing here
changes the state it was given.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import StepFailure
from .linear_algebra import BandedLU
from .state import SecondOrderState
from .planner import (
    SolvePath,
    factorization_path,
    factorize,
    linear_path,
    matrix_path,
    policy_of,
    solve_cache,
)


class Linearization:
    """The dynamics at a state ``y0``: its rate, and stage solves with ``J = df/dy(y0)``.

    Attributes
    ----------
    y0 : ndarray, shape (m,)
        The state, flat (``X``, or ``(x, v)``).
    rate0 : ndarray, shape (m,)
        The weighted rate at ``y0``.
    linear_iterations : int
        CG iterations so far (0 for direct solves).
    path : str
        The path of the last solve (a :class:`SolvePath` value).
    """

    order = 0

    def __init__(self, solver):
        self.solver = solver
        self.policy = policy_of(solver)
        self.linear_iterations = 0
        self.solves = 0
        self._factors: dict[float, object] = {}

    # -- what a method uses ----------------------------------------------------
    def rate(self, y: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        """The weighted rate at ``y``: ``f(X)``, or ``(v, f(x, v))`` (a force, not an acceleration)."""
        raise NotImplementedError

    def weight(self, dy: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        """An increment in the weighted form of a rate: ``dy``, or ``(dx, M dv)``."""
        raise NotImplementedError

    def solve(self, W: np.ndarray, tau: float) -> np.ndarray:  # pragma: no cover - abstract
        """``K`` with ``(I - tau J) K = F``, ``W`` the weighted form of ``F``."""
        raise NotImplementedError

    def unpack(self, y: np.ndarray):  # pragma: no cover - abstract
        """The state for the flat ``y`` (an array, or a :class:`SecondOrderState`)."""
        raise NotImplementedError

    # -- shared ------------------------------------------------------------------
    def _solved(self, factors, b: np.ndarray, what: str, tau: float) -> np.ndarray:
        result = factors.solve(b)
        self.linear_iterations += result.iterations
        self.solves += 1
        self.path = self.reported if self.reported is not None else result.method
        if not result.converged:
            raise StepFailure(f"linear solve of the {what} at tau = {tau:g} failed: {result.describe()}",
                              linear_iterations=self.linear_iterations)
        self.policy.remember(result)
        return result.x


class FirstOrderLinearization(Linearization):
    """``X' = f(X)`` at ``X0``: ``(I - tau J) K = F`` with ``J = df/dX(X0)`` (any sparse Jacobian)."""

    order = 1

    def __init__(self, dynamics, X0: np.ndarray, solver=None, *, jacobian=None):
        super().__init__(solver)
        self.dynamics = dynamics
        self.y0 = X0
        self.rate0 = dynamics.rhs(X0)
        jacobian = dynamics.jacobian(X0) if jacobian is None else jacobian
        # I - tau J has J's structure and the diagonal: J plans its path
        self.planned = matrix_path(jacobian, solver)
        if self.planned is SolvePath.DENSE:
            # small systems never touch scipy.sparse again: building sparse
            # matrices cost about 200 us of a 300 us step of a 2-state system
            self.jacobian = jacobian.toarray() if sp.issparse(jacobian) else np.asarray(jacobian, dtype=float)
            self._identity = np.eye(X0.shape[0])
        else:
            self.jacobian = sp.csr_matrix(jacobian)
            self._identity = sp.identity(X0.shape[0], format="csr")
        self.path, self.reported = self.planned.value, None

    def rate(self, y):
        return self.dynamics.rhs(y)

    def weight(self, dy):
        return dy

    def unpack(self, y):
        return y

    def solve(self, W, tau):
        factors = self._factors.get(tau)
        if factors is None:
            factors = self._factors[tau] = factorize(self.planned, self._identity - tau * self.jacobian, self.solver)
        return self._solved(factors, W, "stage system (I - tau df/dX)", tau)


class SecondOrderLinearization(Linearization):
    """``M x'' = f(x, v)`` at ``(x0, v0)``: stage solves through Baraff-Witkin's matrix on the free dofs."""

    order = 2

    def __init__(self, dynamics, state: SecondOrderState, solver=None, *, evaluation=None):
        super().__init__(solver)
        system = dynamics.system
        self.dynamics, self.system = dynamics, system
        self.n = system.ndof
        self.free = system.free_dofs
        self.mass = system.mass_per_dof
        self.evaluation = dynamics.evaluate(state.x, state.v) if evaluation is None else evaluation
        self.y0 = state.flat()
        self.rate0 = np.concatenate([state.v, self.evaluation.f])
        self.planned = linear_path(system, solver)
        self.path = self.planned.value
        # a linear scene's reused factors report as such, whatever factorization they are
        self.reported = self.path if self.planned is SolvePath.FACTORIZED_ONCE else None
        self._partial = self.free.size != self.n

    def rate(self, y):
        n = self.n
        return np.concatenate([y[n:], self.dynamics.forces(y[:n], y[n:])])

    def weight(self, dy):
        n = self.n
        return np.concatenate([dy[:n], self.mass * dy[n:]])

    def unpack(self, y):
        return SecondOrderState.from_flat(y)

    def solve(self, W, tau):
        n = self.n
        rhs = W[n:] + tau * self.evaluation.dfdx_times(W[:n])
        Kv = self.velocity_solve(rhs, tau)
        return np.concatenate([W[:n] + tau * Kv, Kv])

    def velocity_solve(self, rhs: np.ndarray, tau: float) -> np.ndarray:
        """``K_v`` with ``(M - tau df/dv - tau^2 df/dx) K_v = rhs`` on the free dofs, zero on pinned ones."""
        b = rhs[self.free] if self._partial else rhs
        if not b.any():
            # at rest in equilibrium with the input unchanged: nothing to solve
            self.path = SolvePath.AT_REST.value
            return np.zeros(self.n)
        solution = self._solved(self._factorization(tau), b, "implicit system (M - tau df/dv - tau^2 df/dx)", tau)
        if not self._partial:
            return solution
        Kv = np.zeros(self.n)
        Kv[self.free] = solution
        return Kv

    def _factorization(self, tau: float):
        factors = self._factors.get(tau)
        if factors is None:
            if self.planned is SolvePath.FACTORIZED_ONCE:
                factors = solve_cache(self.system).constant_factorization(tau, lambda: self._factorize(tau))
            else:
                factors = self._factorize(tau)
            self._factors[tau] = factors
        return factors

    def _factorize(self, tau: float):
        system, solver = self.system, self.solver
        path = factorization_path(system, solver)
        if path is SolvePath.BANDED:
            values = system.free_system_values(self.evaluation, tau)
            layout = solve_cache(system).free_band_layout(system)
            pattern = system.pattern
            return factorize_banded(layout, values, lambda u: pattern.free_times(values, u))
        return factorize(path, system.free_system_matrix(self.evaluation, tau), solver)


def factorize_banded(layout, values, matvec):
    """Banded LU of the matrix with these free-pattern ``values`` (``matvec`` for the residual check)."""
    return BandedLU(layout.bands(values), layout.lower, layout.upper, _MatVec(matvec))


class _MatVec:
    """A matrix given by its product, for the residual check (``A @ x``)."""

    __slots__ = ("product",)

    def __init__(self, product):
        self.product = product

    def __matmul__(self, x):
        return self.product(x)


def linearize(dynamics, state, solver=None):
    """The :class:`Linearization` of ``dynamics`` (first or second order) at ``state``."""
    if dynamics.order == 1:
        return FirstOrderLinearization(dynamics, state, solver)
    return SecondOrderLinearization(dynamics, state, solver)


def flat(state) -> np.ndarray:
    """A state as one flat array: ``X``, or ``(x, v)``."""
    return state if isinstance(state, np.ndarray) else state.flat()

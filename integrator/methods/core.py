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
share one, an extrapolation row its substeps) with the solve of its
:class:`~integrator.linalg.LinearSetup`: the plan's (``solver`` is then that
setup), or for a method stepped on its own with a bare policy (or none) the
one :func:`linear_setup` gives by the same rule. A linear scene's constant
matrix is factorized once per ``tau`` for the whole run (:class:`LinearCache`,
kept with the system).

A failed solve raises :class:`~integrator.errors.StepFailure`; nothing here
changes the state it was given.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import StepFailure
from ..linalg.factorizations import (BandedLU, BandLayout, CorrectionTolerance, MatrixMultigrid, MultigridHierarchy,
                                     coarsening_stays_sparse)
from ..linalg.policies import (AMG_STIFFNESS_RATIO, DENSE_SIZE_LIMIT, LinearSetup, LinearSolve, factorize,
                               linear_solve_for, matrix_solve, policy_of)
from ..model.state import SecondOrderState
from .base import StepStats

#: Factorizations of a linear scene's constant matrix kept per system (one per step size).
MAX_CACHED_FACTORIZATIONS = 8


class LinearCache:
    """What the stage solves of one system keep between steps (the system's :meth:`derived` data).

    * ``setups``: the solve and whether it is factorized once, per policy kind and stiffness (:func:`system_setup`);
    * ``factorizations``: a linear scene's constant free-dof matrix, factorized
      once per step ``tau`` (at most :data:`MAX_CACHED_FACTORIZATIONS`);
    * ``multigrid``: the multigrid hierarchy of the scene's springs, built once per
      step ``tau`` and refreshed for each matrix (:meth:`multigrid_hierarchy`);
    * the band layout of the free-dof pattern.
    """

    def __init__(self, system):
        self.setups: dict[tuple[str, bool], tuple[LinearSolve, bool]] = {}
        self.factorizations: dict[float, object] = {}
        self.multigrid: dict[float, MultigridHierarchy | MatrixMultigrid] = {}
        #: the interval's CG memory while an interval of fixed implicit Euler steps solves by CG, else None
        #: (set and cleared by the executor: :class:`~integrator.linalg.factorizations.StepErrorMemory`)
        self.step_memory = None
        self._system = system
        self._coarsens_sparsely: bool | None = None  # see coarsens_sparsely
        pattern = system.pattern
        self.band_layout = BandLayout(pattern.free_indptr, pattern.free_indices, pattern.n_free)

    def constant_factorization(self, tau: float, build):
        """The factorization for ``tau`` of a linear scene, built by ``build()`` at first use."""
        factors = self.factorizations.get(tau)
        if factors is None:
            if len(self.factorizations) >= MAX_CACHED_FACTORIZATIONS:
                self.factorizations.clear()
            factors = self.factorizations[tau] = build()
        return factors


    @property
    def coarsens_sparsely(self) -> bool:
        """Whether multigrid suits the scene's spring graph (:func:`~integrator.linalg.factorizations.
        coarsening_stays_sparse` on the particles), decided once."""
        if self._coarsens_sparsely is None:
            system = self._system
            springs, n = system.scene.springs, system.scene.n_particles
            pairs = np.zeros((0, 2), dtype=np.int64) if springs is None else springs.pairs.astype(np.int64)
            graph = sp.coo_matrix((np.ones(2 * len(pairs)), (np.concatenate([pairs[:, 0], pairs[:, 1]]),
                                                              np.concatenate([pairs[:, 1], pairs[:, 0]]))),
                                  shape=(n, n)).tocsr()
            self._coarsens_sparsely = coarsening_stays_sparse(graph)
        return self._coarsens_sparsely

    def multigrid_hierarchy(self, tau: float) -> MultigridHierarchy | MatrixMultigrid | None:
        """The scene's multigrid for the matrices of ``tau``, built at first use: None where its spring graph's
        coarse levels would fill in (Jacobi then); pyamg's set-up per matrix for a scene that is not
        particles of three free dofs each."""
        if not self.coarsens_sparsely:
            return None
        hierarchy = self.multigrid.get(tau)
        if hierarchy is None:
            system = self._system
            springs, free = system.scene.springs, system.free_dofs
            # the first one built: the others are its siblings (MultigridHierarchy.sibling, pyamg's set-up once)
            first = next(iter(self.multigrid.values()), None)
            if len(self.multigrid) >= MAX_CACHED_FACTORIZATIONS:
                self.multigrid = {kept: h for kept, h in self.multigrid.items() if h is first}
            if (system.scene.dim != 3 or springs is None or free.size % 3
                    or np.any(free.reshape(-1, 3) % 3 != np.arange(3))):
                hierarchy = self.multigrid[tau] = MatrixMultigrid()
            elif first is not None:
                hierarchy = self.multigrid[tau] = first.sibling()
            else:
                hierarchy = self.multigrid[tau] = MultigridHierarchy.from_springs(
                    springs.pairs.astype(np.int64), springs.stiffness, system.mass_per_dof, free, tau)
        return hierarchy


def system_setup(system, solver=None, *, step: float | None = None) -> LinearSetup:
    """How a mass-spring ``system``'s implicit matrices are solved under the policy ``solver``.

    By the structure of its free-dof matrix (:func:`~integrator.linalg.policies.linear_solve_for`)
    and, given a plan's ``step``, whether that step makes it stiff (``tau^2 k_max / m_min`` at least
    :data:`~integrator.linalg.policies.AMG_STIFFNESS_RATIO`), decided once per system, policy kind
    and stiffness; a linear scene's constant matrix is factorized once per step size unless it is
    tiny or solved by CG.
    """
    policy = policy_of(solver)
    cache = system.derived(LinearCache)
    stiff = step is not None and system.step_stiffness(step) >= AMG_STIFFNESS_RATIO
    found = cache.setups.get((policy.kind, stiff))
    if found is None:
        size = system.pattern.n_free
        solve = linear_solve_for(size, cache.band_layout.width, policy, stiff=stiff)
        if solve is LinearSolve.CG_AMG and not cache.coarsens_sparsely:
            solve = LinearSolve.CG  # (a spring graph whose multigrid fills in: Jacobi, bounded by the work limit)
        once = system.linear and size > DENSE_SIZE_LIMIT and solve in (LinearSolve.BANDED, LinearSolve.SPARSE_LU)
        found = cache.setups[policy.kind, stiff] = (solve, once)
    return LinearSetup(policy, *found)


def first_order_solve(size: int, jacobian, solver=None) -> LinearSolve:
    """The solve of a first-order system's ``I - tau df/dX``: dense when small, else by ``jacobian()``'s structure."""
    policy = policy_of(solver)
    if policy.kind != "cg" and size <= DENSE_SIZE_LIMIT:
        return LinearSolve.DENSE  # without evaluating the Jacobian
    return matrix_solve(jacobian(), policy)


def linear_setup(dynamics, state, solver=None) -> LinearSetup:
    """The setup of ``dynamics``' stage solves: ``solver`` itself when it is a plan's, else the rule's for its policy."""
    if isinstance(solver, LinearSetup):
        return solver
    if dynamics.order == 1:
        return LinearSetup(policy_of(solver), first_order_solve(dynamics.size, lambda: dynamics.jacobian(state), solver))
    return system_setup(dynamics.system, solver)


class Linearization:
    """The dynamics at a state ``y0``: its rate, and stage solves with ``J = df/dy(y0)``.

    Attributes
    ----------
    y0 : ndarray, shape (m,)
        The state, flat (``X``, or ``(x, v)``).
    rate0 : ndarray, shape (m,)
        The weighted rate at ``y0``.
    setup : LinearSetup
        The policy and its solve.
    linear_iterations : int
        CG iterations so far (0 for direct solves).
    at_rest, fell_back : bool
        What the last solve met: a zero right-hand side (nothing solved), or
        CG not converging and SuperLU finishing.
    """

    order = 0

    #: the solves are a Newton correction's (:class:`SecondOrderLinearization`)
    _correction = False

    def __init__(self, setup: LinearSetup):
        self.setup = setup
        self.policy = setup.policy
        self.linear_iterations = 0
        self.at_rest = self.fell_back = False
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

    def stats(self, *, linear_iterations: int | None = None, newton_iterations: int = 0) -> StepStats:
        """The step's statistics with this linearization's last solve (``linear_iterations``: default its own)."""
        return StepStats(self.linear_iterations if linear_iterations is None else linear_iterations,
                         newton_iterations, at_rest=self.at_rest, fell_back=self.fell_back)

    # -- shared ------------------------------------------------------------------
    def _solved(self, factors, b: np.ndarray, what: str, tau: float) -> np.ndarray:
        result = factors.solve(b)
        self.linear_iterations += result.iterations
        self.at_rest, self.fell_back = False, result.fell_back
        if not result.converged:
            raise StepFailure(f"linear solve of the {what} at tau = {tau:g} failed: {result.describe()}",
                              linear_iterations=self.linear_iterations)
        if not self._correction:  # (a correction's solution warm-starts no step's solve)
            self.policy.remember(result)
        return result.x


class FirstOrderLinearization(Linearization):
    """``X' = f(X)`` at ``X0``: ``(I - tau J) K = F`` with ``J = df/dX(X0)`` (any sparse Jacobian)."""

    order = 1

    def __init__(self, dynamics, X0: np.ndarray, solver=None, *, jacobian=None):
        jacobian = dynamics.jacobian(X0) if jacobian is None else jacobian
        super().__init__(solver if isinstance(solver, LinearSetup) else
                         LinearSetup(policy_of(solver), first_order_solve(X0.shape[0], lambda: jacobian, solver)))
        self.dynamics = dynamics
        self.y0 = X0
        self.rate0 = dynamics.rhs(X0)
        # I - tau J has J's structure and the diagonal
        if self.setup.solve is LinearSolve.DENSE:
            # small systems never touch scipy.sparse again: building sparse
            # matrices cost about 200 us of a 300 us step of a 2-state system
            self.jacobian = jacobian.toarray() if sp.issparse(jacobian) else np.asarray(jacobian, dtype=float)
            self._identity = np.eye(X0.shape[0])
        else:
            self.jacobian = sp.csr_matrix(jacobian)
            self._identity = sp.identity(X0.shape[0], format="csr")

    def rate(self, y):
        return self.dynamics.rhs(y)

    def weight(self, dy):
        return dy

    def unpack(self, y):
        return y

    def solve(self, W, tau):
        factors = self._factors.get(tau)
        if factors is None:
            factors = self._factors[tau] = factorize(self.setup.solve, self._identity - tau * self.jacobian, self.policy)
        return self._solved(factors, W, "stage system (I - tau df/dX)", tau)


class SecondOrderLinearization(Linearization):
    """``M x'' = f(x, v)`` at ``(x0, v0)``: stage solves through Baraff-Witkin's matrix on the free dofs."""

    order = 2

    def __init__(self, dynamics, state: SecondOrderState, solver=None, *, evaluation=None, correction: bool = False):
        """``correction``: the solves are a Newton correction's, to
        :class:`~integrator.linalg.factorizations.CorrectionTolerance` where the interval's CG solves are only as
        exact as the step (else a CG solve uses the interval's memory of implicit Euler's steps, where it keeps
        one: :class:`~integrator.linalg.factorizations.StepErrorMemory`)."""
        system = dynamics.system
        self._correction = correction
        super().__init__(solver if isinstance(solver, LinearSetup) else system_setup(system, solver))
        self.dynamics, self.system = dynamics, system
        self.n = system.ndof
        self.free = system.free_dofs
        self.mass = system.mass_per_dof
        self.evaluation = dynamics.evaluate(state.x, state.v) if evaluation is None else evaluation
        self.y0 = state.flat()
        self.rate0 = np.concatenate([state.v, self.evaluation.f])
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
            self.at_rest, self.fell_back = True, False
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
            if self.setup.factorized_once:
                factors = self.system.derived(LinearCache).constant_factorization(tau, lambda: self._factorize(tau))
            else:
                factors = self._factorize(tau)
            self._factors[tau] = factors
        return factors

    def _factorize(self, tau: float):
        solve = self.setup.solve
        if solve is LinearSolve.BANDED:
            values = self.dynamics.free_system_values(self.evaluation, tau)
            layout = self.system.derived(LinearCache).band_layout
            pattern = self.system.pattern
            return BandedLU(layout.bands(values), layout.lower, layout.upper,
                            _MatVec(lambda u: pattern.free_times(values, u)))
        cache = self.system.derived(LinearCache)
        # (the multigrid's levels are 3x3 blocks: its matrix is made so, not converted, where the scene allows)
        matrix = self.dynamics.free_system_matrix(self.evaluation, tau, blocked=solve is LinearSolve.CG_AMG)
        return factorize(solve, matrix, self.policy,
                         multigrid=lambda: cache.multigrid_hierarchy(tau),
                         step_memory=self._step_memory(cache), tau=tau)

    def _step_memory(self, cache):
        """The interval's CG memory of implicit Euler's steps, or for a correction its tolerance where the interval
        keeps one (else its solves are to ``rtol``, as every solve of the interval)."""
        if self._correction:
            return None if cache.step_memory is None else CorrectionTolerance()
        return cache.step_memory


def newton_iteration(dynamics, state, dx, dv, h, solver, *, correction: bool = False):
    """One Newton iteration of implicit Euler's equations ``x1 = x0 + h v1``, ``M (v1 - v0) = h f(x1, v1)``
    from the iterate ``(x0 + dx, v0 + dv)`` (``state`` is ``(x0, v0)``): ``(dx, dv, ddv, linearization)``
    after it, ``ddv`` its velocity correction.

    Unknowns ``(dx, dv)`` with residuals ``R1 = dx - h (v0 + dv)`` and ``R2 = M dv - h f(x0 + dx, v0 + dv)``.
    Eliminating ``dx`` from the Newton system leaves ``(M - h df/dv - h^2 df/dx) ddv = -R2 - h df/dx R1``.
    Starting from ``(0, 0)``, ``R1 = -h v0`` and this is the Baraff-Witkin step. ``correction``: this
    iteration corrects a step already taken (its solve then to :class:`~integrator.linalg.factorizations.
    CorrectionTolerance`).
    """
    x0, v0 = state.x, state.v
    lin = SecondOrderLinearization(dynamics, SecondOrderState(x0 + dx, v0 + dv), solver, correction=correction)
    r1 = dx - h * (v0 + dv)
    r2 = dynamics.mass_per_dof * dv - h * lin.evaluation.f
    ddv = lin.velocity_solve(-r2 - h * lin.evaluation.dfdx_times(r1), h)
    dv = dv + ddv
    return h * (v0 + dv), dv, ddv, lin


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

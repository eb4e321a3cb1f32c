"""Which linear solve a matrix of a given structure gets, and the policies a caller may choose from.

:class:`LinearSolve` names the solves (the factorizations of
:mod:`integrator.linalg.factorizations`); :func:`linear_solve_for` is the one
rule that picks one from a matrix's size and band under a policy, with the
thresholds beside it. The policies (:class:`DirectSolver`,
:class:`ConjugateGradient`, :class:`AutoSolver`, the default) are options for
that rule and the settings of their CG solves, not solvers with choices of
their own. :class:`LinearSetup` is a rule's answer for one system, as a plan
hands it to the methods.

The measurements behind the thresholds are in docs/benchmarks.md ("Solve-path
thresholds").
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from .factorizations import (
    BandedLU,
    BandLayout,
    ConjugateGradientSolve,
    DenseLU,
    LinearSolveResult,
    SparseLU,
    band_layout_of,
)


class LinearSolve(str, enum.Enum):
    """A linear solve of the implicit systems (its value is the name ``solver_path`` reports)."""

    DENSE = "dense"
    BANDED = "banded"
    SPARSE_LU = "sparse_lu"
    #: Jacobi-preconditioned conjugate gradients
    CG = "cg"
    #: conjugate gradients preconditioned by pyamg's smoothed aggregation
    CG_AMG = "cg_amg"

    @property
    def iterative(self) -> bool:
        return self in (LinearSolve.CG, LinearSolve.CG_AMG)


# -- thresholds (measured: docs/benchmarks.md, "Solve-path thresholds") ----------------

#: Systems with at most this many unknowns are solved densely: LAPACK's dense
#: LU is then cheaper than building a band or SuperLU's data structures.
DENSE_SIZE_LIMIT = 64
#: Matrices whose band (lower + upper + 1 diagonals) is at most this wide are
#: solved by banded LU (faster than SuperLU up to cloth:6's band of 77, slower
#: from cloth:20's 245). A chain's band stays 11 at any length, so long chains
#: stay banded (and exact) instead of going to CG.
BANDED_WIDTH_LIMIT = 96
#: Wider systems with more unknowns than this are solved by CG first (auto policy) ...
CG_MIN_SIZE = 1000
#: ... and from this size on with a multigrid preconditioner: Jacobi's
#: iteration count grows with the size and as a cloth deforms, smoothed
#: aggregation's stays (a 3x3 block-Jacobi did no better than Jacobi).
AMG_MIN_SIZE = 10_000
#: ... and from this size where the step makes the matrix stiff: ``tau^2 k_max / m_min`` of at least
#: :data:`AMG_STIFFNESS_RATIO` (a plan's step; :meth:`~integrator.model.system.MassSpringSystem.step_stiffness`).
#: Jacobi's iterations grow as the square root of that ratio, the multigrid's do not. Measured on the
#: falling cloth, per step (2026-12-18, docs/benchmarks.md, "Solve-path thresholds"): 3 072 unknowns
#: at ratios 284, 2 840 and 2.8e5 Jacobi / multigrid 2.5, 2.1 and 5.0; 6 075 at 562, 5 630, 5.6e5:
#: 1.6, 2.7, 7.2; at ratios 1-2 multigrid lost 4-5x; at 1 200 unknowns it lost at every ratio
#: (0.02-0.72: its V-cycle's fixed cost).
AMG_STIFF_MIN_SIZE = 3_000
AMG_STIFFNESS_RATIO = 100.0
#: CG iterations before the auto policy gives up on CG for a solve (the stiff
#: 10^4-particle cloth converges in about 500; an indefinite system may never).
CG_MAX_ITERATIONS = 2000
#: ... with the multigrid preconditioner, whose V-cycle costs a dozen products: it converged in
#: 8-31 iterations on cloth (docs/benchmarks.md); one that has not after this many will not, and
#: 2000 V-cycles on a random graph of 20 000 particles ran for minutes (issue 26).
AMG_MAX_ITERATIONS = 200


# -- policies ---------------------------------------------------------------------

class DirectSolver:
    """Policy: direct solves only (dense, banded or sparse LU, by the matrix's structure)."""

    kind = "direct"

    def __repr__(self) -> str:
        return "DirectSolver()"

    def cg_options(self, n: int, solve: "LinearSolve | None" = None):  # pragma: no cover - the rule never gives
        # this policy a CG solve
        raise ValueError("the direct policy has no CG options")

    def remember(self, result: LinearSolveResult) -> None:
        """Nothing to remember: direct solves need no warm start."""

    def solve(self, A, b: np.ndarray) -> LinearSolveResult:
        """Solve ``A x = b`` once, with the solve this policy gives the matrix."""
        return solve_linear(A, b, self)


class ConjugateGradient:
    """Policy: preconditioned conjugate gradients (Jacobi or multigrid) for every solve.

    Parameters
    ----------
    rtol : float
        Relative residual to reach.
    maxiter : int or None
        Iteration cap; ``None`` means ``10 n``.
    preconditioner : {"jacobi", "amg"}
        ``"amg"``: pyamg's smoothed aggregation (see
        :func:`integrator.linalg.factorizations._multigrid`).
    """

    kind = "cg"

    def __init__(self, *, rtol: float = 1e-10, maxiter: int | None = None, preconditioner: str = "jacobi"):
        if not (np.isfinite(rtol) and rtol > 0):
            raise ValueError(f"`rtol` must be positive and finite, got {rtol!r}.")
        if preconditioner not in ("jacobi", "amg"):
            raise ValueError(f"`preconditioner` must be 'jacobi' or 'amg', got {preconditioner!r}.")
        self.rtol, self.maxiter, self.preconditioner = rtol, maxiter, preconditioner

    def __repr__(self) -> str:
        return f"ConjugateGradient(rtol={self.rtol!r}, maxiter={self.maxiter!r}, preconditioner={self.preconditioner!r})"

    def cg_options(self, n: int, solve: "LinearSolve | None" = None) -> dict:
        """The settings of its CG solves of ``n`` unknowns (its own preconditioner, whatever the ``solve``)."""
        return dict(rtol=self.rtol, maxiter=self.maxiter if self.maxiter is not None else 10 * n,
                    multigrid=self.preconditioner == "amg", fallback=False, warm_start=None)

    def remember(self, result: LinearSolveResult) -> None:
        """Nothing to remember: this policy starts CG from zero."""

    def solve(self, A, b: np.ndarray) -> LinearSolveResult:
        return solve_linear(A, b, self)


class AutoSolver:
    """Policy (the default): direct solves where they are cheap, warm-started CG for large wide systems.

    Dense, banded or sparse LU below :data:`CG_MIN_SIZE` unknowns or within
    :data:`BANDED_WIDTH_LIMIT`; above, CG (Jacobi, and multigrid from
    :data:`AMG_MIN_SIZE`), falling back to SuperLU when CG does not converge
    (the exact Jacobian of moving damped springs is not symmetric), so the
    step is never lost; the result says which solver produced it.

    The previous solution of the same size warm-starts CG when its residual
    is smaller than that of zero (successive steps solve for related
    velocity changes; on the falling cloth this saved 0-3% of the
    iterations). It decides the next solution's round-off, so it is part of
    an FMU's state (:attr:`previous_solution`).
    """

    kind = "auto"

    def __init__(self, *, rtol: float = 1e-10, warm_start: bool = True):
        if not (np.isfinite(rtol) and rtol > 0):
            raise ValueError(f"`rtol` must be positive and finite, got {rtol!r}.")
        self.rtol = rtol
        #: False for the shared default policy: a warm start remembered across
        #: unrelated callers would make a run's round-off depend on what ran before.
        self.keeps_warm_start = warm_start
        self.previous_solution: np.ndarray | None = None

    def __repr__(self) -> str:
        return f"AutoSolver(rtol={self.rtol!r}, warm_start={self.keeps_warm_start!r})"

    def warm_start(self, A, b: np.ndarray):
        previous = self.previous_solution
        if previous is not None and previous.shape == b.shape and np.linalg.norm(b - A @ previous) < np.linalg.norm(b):
            return previous
        return None

    def cg_options(self, n: int, solve: "LinearSolve | None" = None) -> dict:
        """The settings of its CG solves of ``n`` unknowns: multigrid where the rule chose ``CG_AMG`` (``solve``,
        :func:`linear_solve_for`), or without the rule's choice from :data:`AMG_MIN_SIZE`."""
        multigrid = solve is LinearSolve.CG_AMG if solve is not None else n >= AMG_MIN_SIZE
        return dict(rtol=self.rtol, maxiter=AMG_MAX_ITERATIONS if multigrid else CG_MAX_ITERATIONS,
                    multigrid=multigrid, fallback=True, warm_start=self.warm_start)

    def remember(self, result: LinearSolveResult) -> None:
        if self.keeps_warm_start and result.converged and result.iterations:
            self.previous_solution = result.x.copy()

    def solve(self, A, b: np.ndarray) -> LinearSolveResult:
        return solve_linear(A, b, self)


#: The policy when the caller names none: auto, without a warm start (stateless).
DEFAULT_POLICY = AutoSolver(warm_start=False)


def policy_of(solver):
    """The policy ``solver`` stands for (``None``: auto, stateless)."""
    return DEFAULT_POLICY if solver is None else solver


def cg_settings(policy, n: int) -> tuple:
    """The settings ``policy``'s CG solves of ``n`` unknowns get, as plain ``(name, value)`` pairs
    (tolerance, iteration cap, preconditioner, fallback; not the warm start, the policy's state)."""
    if policy.kind == "direct":
        return ()
    return tuple((name, value) for name, value in sorted(policy.cg_options(n).items()) if name != "warm_start")


# -- the rule ---------------------------------------------------------------------

def linear_solve_for(size: int, band_width: int, policy, *, stiff: bool = False) -> LinearSolve:
    """The solve of a matrix of ``size`` unknowns whose band is ``band_width`` diagonals, under ``policy``
    (``stiff``: its ``tau^2 k_max / m_min`` reaches :data:`AMG_STIFFNESS_RATIO`)."""
    kind = policy_of(policy).kind
    if kind == "cg":
        return LinearSolve.CG
    if size <= DENSE_SIZE_LIMIT:
        return LinearSolve.DENSE
    if band_width <= BANDED_WIDTH_LIMIT:
        return LinearSolve.BANDED
    if kind == "auto" and size >= CG_MIN_SIZE:
        multigrid = size >= AMG_MIN_SIZE or (stiff and size >= AMG_STIFF_MIN_SIZE)
        return LinearSolve.CG_AMG if multigrid else LinearSolve.CG
    return LinearSolve.SPARSE_LU


def matrix_solve(A, policy=None) -> LinearSolve:
    """The solve of one given matrix (first-order systems, standalone solves)."""
    n = A.shape[0]
    if policy_of(policy).kind != "cg" and n <= DENSE_SIZE_LIMIT:
        return LinearSolve.DENSE  # (without looking at the band)
    layout = band_layout_of(sp.csr_matrix(A)) if sp.issparse(A) else None
    return linear_solve_for(n, layout.width if layout is not None else n, policy)


class LinearSetup(NamedTuple):
    """How a system's implicit matrices are solved: the policy, its solve, and whether once per step size.

    ``factorized_once``: the matrix is constant (a linear scene), so it is
    factorized once per step size for the whole run and reused.
    """

    policy: object
    solve: LinearSolve
    factorized_once: bool = False


# -- carrying it out ----------------------------------------------------------------

def factorize(solve: LinearSolve, A, policy=None, *, layout: BandLayout | None = None, multigrid=None,
              step_memory=None, tau: float = 0.0):
    """A factorization of the matrix ``A`` (CSR or dense) for ``solve``; its ``solve(b)`` gives a result.

    ``layout`` is the band layout of ``A``'s CSR structure when the caller
    has it cached (banded solve); ``multigrid()`` the scene's kept
    :class:`~integrator.linalg.factorizations.MultigridHierarchy` for a
    multigrid-preconditioned CG (called only there); ``step_memory`` and
    ``tau`` a CG solve only as exact as the step (:class:`StepErrorMemory`).
    """
    if solve is LinearSolve.DENSE:
        return DenseLU(A.toarray() if sp.issparse(A) else A)
    if solve is LinearSolve.BANDED:
        csr = sp.csr_matrix(A)
        layout = layout if layout is not None else band_layout_of(csr)
        return BandedLU(layout.bands(csr.data), layout.lower, layout.upper, csr)
    if solve is LinearSolve.SPARSE_LU:
        return SparseLU(A)
    return ConjugateGradientSolve(A, **policy_of(policy).cg_options(A.shape[0], solve), hierarchy=multigrid,
                                  step_memory=step_memory, tau=tau)


def solve_linear(A, b: np.ndarray, policy=None) -> LinearSolveResult:
    """Solve ``A x = b`` once, with the solve :func:`matrix_solve` gives ``A``."""
    result = factorize(matrix_solve(A, policy), A, policy).solve(b)
    policy_of(policy).remember(result)
    return result

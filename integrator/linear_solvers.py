"""Linear solvers for the implicit steps' systems ``A dx = b``.

Two families, as the slides suggest:

* :class:`DirectSolver` -- dense LU for tiny systems (below
  :data:`DENSE_SIZE_LIMIT` unknowns, where scipy.sparse's per-call overhead
  dominates), banded LU (LAPACK gbsv) for narrow-banded ones (chains, small
  cloth), sparse LU (SuperLU) otherwise.
* :class:`ConjugateGradient` -- CG with a Jacobi (diagonal) preconditioner,
  for large symmetric positive definite systems.

Both return a :class:`LinearSolveResult` with a convergence flag, the
iteration count and the *true* relative residual ``|b - A x| / |b|``,
recomputed after the solve: CG's own recursive residual can drift from the
true one (and is meaningless on a non-symmetric matrix), so it is not trusted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

#: Systems with at most this many unknowns are solved densely: for them
#: numpy's LAPACK call is cheaper than building SuperLU's data structures.
DENSE_SIZE_LIMIT = 64

#: Matrices whose band (lower + upper + 1 diagonals) is at most this wide are
#: solved by banded LU: measured 2.7x faster than SuperLU on chain:50 (band 11,
#: 147 unknowns: 0.13 against 0.36 ms) and cloth:6 (band 77, 102 unknowns), and
#: slower from cloth:20 (band 245) on.
BANDED_WIDTH_LIMIT = 96

#: Relative residual above which a direct solve is reported as failed
#: (a singular or badly conditioned matrix; round-off alone stays far below).
DIRECT_RESIDUAL_LIMIT = 1e-8


@dataclass(frozen=True)
class LinearSolveResult:
    """Outcome of one linear solve.

    Attributes
    ----------
    x : ndarray, shape (n,)
        The solution (meaningless when ``converged`` is false).
    converged : bool
        Whether the solve met its tolerance.
    iterations : int
        Iterations taken (0 for direct solves).
    residual : float
        True relative residual ``|b - A x|_2 / |b|_2`` (0 when ``b = 0``).
    method : str
        Which path ran: ``"dense"``, ``"banded"``, ``"sparse_lu"`` or ``"cg"``.
    """

    x: np.ndarray
    converged: bool
    iterations: int
    residual: float
    method: str

    def describe(self) -> str:
        return (
            f"{self.method} solve {'converged' if self.converged else 'did not converge'}: "
            f"{self.iterations} iterations, relative residual {self.residual:.3e}"
        )


def relative_residual(A, x: np.ndarray, b: np.ndarray) -> float:
    """Return ``|b - A x|_2 / |b|_2``, or ``|A x|_2`` when ``b`` is zero."""
    r = b - A @ x
    b_norm = np.linalg.norm(b)
    r_norm = np.linalg.norm(r)
    if not np.isfinite(r_norm):
        return float("inf")
    return float(r_norm / b_norm) if b_norm > 0 else float(r_norm)


class DirectSolver:
    """Direct solve: dense LU for tiny systems, sparse LU otherwise.

    Exact up to round-off for any non-singular matrix (symmetric or not);
    dense, banded or sparse LU by the matrix's size and band (all pivoting).
    A singular matrix, or one so ill-conditioned that the residual exceeds
    :data:`DIRECT_RESIDUAL_LIMIT`, is reported as not converged.
    """

    name = "direct"
    #: A constant matrix may be factorized once and the factors reused (see steppers).
    reuses_factorizations = True

    def solve(self, A, b: np.ndarray, x0: np.ndarray | None = None) -> LinearSolveResult:
        n = b.shape[0]
        if n <= DENSE_SIZE_LIMIT:
            dense = A.toarray() if sp.issparse(A) else np.asarray(A)
            method = "dense"
            try:
                x = np.linalg.solve(dense, b)
            except np.linalg.LinAlgError:
                return LinearSolveResult(np.full(n, np.nan), False, 0, float("inf"), method)
            residual = relative_residual(dense, x, b)
        elif (banded := _banded_form(A)) is not None:
            method = "banded"
            bands, lower_upper = banded
            try:
                x = scipy.linalg.solve_banded(lower_upper, bands, b, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):  # exactly singular
                return LinearSolveResult(np.full(n, np.nan), False, 0, float("inf"), method)
            residual = relative_residual(A, x, b)
        else:
            method = "sparse_lu"
            matrix = sp.csc_matrix(A)
            try:
                x = spla.splu(matrix).solve(b)
            except RuntimeError:  # SuperLU: "Factor is exactly singular"
                return LinearSolveResult(np.full(n, np.nan), False, 0, float("inf"), method)
            residual = relative_residual(matrix, x, b)
        converged = bool(np.all(np.isfinite(x)) and residual <= DIRECT_RESIDUAL_LIMIT)
        return LinearSolveResult(x, converged, 0, residual, method)


def _banded_form(A):
    """``(bands, (lower, upper))`` of a CSR matrix in LAPACK's banded storage, or None if its band is too wide."""
    if not sp.issparse(A) or A.format != "csr":
        return None
    n = A.shape[0]
    rows = np.repeat(np.arange(n), np.diff(A.indptr))
    offsets = rows - A.indices  # > 0 below the diagonal
    if offsets.size == 0:
        return None
    lower, upper = int(offsets.max()), int(-offsets.min())
    lower, upper = max(lower, 0), max(upper, 0)
    if lower + upper + 1 > BANDED_WIDTH_LIMIT:
        return None
    bands = np.zeros((lower + upper + 1, n))
    if A.has_canonical_format:
        bands[upper + offsets, A.indices] = A.data
    else:  # duplicate entries count as their sum, as in the matrix's products
        np.add.at(bands, (upper + offsets, A.indices), A.data)
    return bands, (lower, upper)


class ConjugateGradient:
    """Preconditioned conjugate gradients (scipy.sparse.linalg.cg), Jacobi or multigrid.

    Valid for symmetric positive definite matrices, which the Baraff-Witkin
    system ``M - h df/dv - h^2 df/dx`` is for springs under tension with
    symmetric damping. On other matrices it may fail; the failure is then
    reported through the flag and the true residual, never hidden.

    Parameters
    ----------
    rtol : float
        Relative residual to reach.
    maxiter : int or None
        Iteration cap; ``None`` means ``10 n``.
    preconditioner : {"jacobi", "amg"}
        ``"amg"``: pyamg's smoothed aggregation, set up for every solve, with
        the three translations as near-null space when ``n`` is a multiple of
        3 (the dofs of 3-D particles).
    """

    name = "cg"

    def __init__(self, *, rtol: float = 1e-10, maxiter: int | None = None, preconditioner: str = "jacobi"):
        if not (np.isfinite(rtol) and rtol > 0):
            raise ValueError(f"`rtol` must be positive and finite, got {rtol!r}.")
        if preconditioner not in ("jacobi", "amg"):
            raise ValueError(f"`preconditioner` must be 'jacobi' or 'amg', got {preconditioner!r}.")
        self.rtol = rtol
        self.maxiter = maxiter
        self.preconditioner = preconditioner
        self.name = "cg" if preconditioner == "jacobi" else "cg_amg"

    def _preconditioner(self, matrix, diagonal):
        if self.preconditioner == "jacobi":
            return sp.diags(1.0 / diagonal)
        import pyamg  # only large scenes need it

        n = matrix.shape[0]
        near_null = np.kron(np.ones((n // 3, 1)), np.eye(3)) if n % 3 == 0 else None
        hierarchy = pyamg.smoothed_aggregation_solver(matrix, B=near_null, strength=("symmetric", {"theta": 0.0}),
                                                      max_coarse=500)
        return hierarchy.aspreconditioner(cycle="V")

    def solve(self, A, b: np.ndarray, x0: np.ndarray | None = None) -> LinearSolveResult:
        n = b.shape[0]
        matrix = sp.csr_matrix(A)
        diagonal = matrix.diagonal()
        if np.any(diagonal <= 0) or not np.all(np.isfinite(diagonal)):
            # Jacobi needs a positive diagonal; an SPD matrix always has one.
            return LinearSolveResult(np.full(n, np.nan), False, 0, float("inf"), self.name)
        preconditioner = self._preconditioner(matrix, diagonal)
        iterations = 0

        def count(_xk):
            nonlocal iterations
            iterations += 1

        maxiter = self.maxiter if self.maxiter is not None else 10 * n
        x, info = spla.cg(
            matrix, b, x0=x0, rtol=self.rtol, atol=0.0, maxiter=maxiter, M=preconditioner, callback=count
        )
        residual = relative_residual(matrix, x, b)
        # Allow a little slack over rtol: the recursive residual CG stops on
        # and the true residual differ by round-off.
        converged = bool(info == 0 and np.all(np.isfinite(x)) and residual <= 10 * self.rtol)
        return LinearSolveResult(x, converged, iterations, residual, self.name)


class AutoSolver:
    """Direct solves for small systems, warm-started CG for large ones: Jacobi, then multigrid.

    Chosen by measurement on the stiff cloth (h = 1/60, ``rtol = 1e-8``, with
    the definite spring Jacobian; see the README): at 3 000 unknowns Jacobi-CG
    took 35-45 ms against 110 ms for SuperLU and beat pyamg's smoothed
    aggregation (setup 23 ms, then 44 iterations of 1.7 ms). But Jacobi's
    iteration count grows as the cloth deforms and with its size (30 000
    unknowns: 350 at the second step, 1 300 by the tenth; 300 000: ~750),
    while smoothed aggregation with the three translations as near-null space
    stays at 70-80 and 25 iterations: at 30 000 unknowns 1.9 s against 2.9 s
    per solve, at 300 000 11 s against 21 s (SuperLU: 3.4 s and minutes).
    The hierarchy is rebuilt for every solve: reused for the next step it
    needed 5x the iterations. A 3x3 block-Jacobi did no better than Jacobi. The previous solution of the same size
    warm-starts CG when its residual is smaller than that of zero (successive
    steps solve for related velocity changes; on the falling cloth the saving
    measured only 0-3% of the iterations, as the acceleration changes from
    step to step). When CG does not converge (the exact Jacobian of moving damped
    springs is not symmetric) the solve falls back to SuperLU, so the step is
    never lost; the result says which solver produced it.
    """

    name = "auto"
    reuses_factorizations = True

    #: Systems with more unknowns than this are solved by CG first.
    CG_MIN_SIZE = 1000
    #: ... and from this size on with a multigrid preconditioner.
    AMG_MIN_SIZE = 10_000
    #: CG iterations before giving up on CG for this solve (the stiff 10^4-particle
    #: cloth converges in about 500; an indefinite system may never converge).
    CG_MAX_ITERATIONS = 2000

    def __init__(self, *, rtol: float = 1e-10):
        self.direct = DirectSolver()
        self.cg = ConjugateGradient(rtol=rtol, maxiter=self.CG_MAX_ITERATIONS)
        self.cg_amg = ConjugateGradient(rtol=rtol, maxiter=self.CG_MAX_ITERATIONS, preconditioner="amg")
        #: The last converged solution, the next solve's warm start (public: it is
        #: part of an FMU's state).
        self.previous_solution: np.ndarray | None = None

    def solve(self, A, b: np.ndarray, x0: np.ndarray | None = None) -> LinearSolveResult:
        n = b.shape[0]
        if n < self.CG_MIN_SIZE:
            return self.direct.solve(A, b)
        if x0 is None and self.previous_solution is not None and self.previous_solution.shape == b.shape:
            # warm start only when it beats starting from zero (one extra product)
            if np.linalg.norm(b - A @ self.previous_solution) < np.linalg.norm(b):
                x0 = self.previous_solution
        cg = self.cg_amg if n >= self.AMG_MIN_SIZE else self.cg
        result = cg.solve(A, b, x0)
        if not result.converged:
            fallback = self.direct.solve(A, b)
            result = LinearSolveResult(fallback.x, fallback.converged, result.iterations, fallback.residual,
                                       f"{cg.name}_then_sparse_lu")
        if result.converged:
            self.previous_solution = result.x.copy()
        return result

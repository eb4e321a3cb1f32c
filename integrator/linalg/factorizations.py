"""Factorizations of the implicit systems' matrices: the mechanics, without the choice.

Which factorization a matrix gets is decided elsewhere (:mod:`integrator.linalg.policies`
for a given structure, :func:`integrator.stepping.plan.plan` for a step); this module
only carries it out. Every
factorization is made once and then solves any number of right-hand sides:
a Rosenbrock step solves all its stages with one matrix, an extrapolation row
all its substeps, and a linear scene's constant matrix is factorized once per
step size for the whole run.

* :class:`DenseLU` -- LAPACK ``getrf``/``getrs``, for small systems;
* :class:`BandedLU` -- LAPACK ``gbtrf``/``gbtrs`` on the band, for chains and
  narrow cloth (the band is ``lower + upper + 1`` diagonals wide);
* :class:`SparseLU` -- SuperLU;
* :class:`ConjugateGradientSolve` -- preconditioned CG (Jacobi or pyamg's
  smoothed aggregation: a scene's :class:`MultigridHierarchy`, built once and
  refreshed per matrix, or one built for the matrix alone), with a SuperLU
  fallback when CG does not converge.

Each solve returns a :class:`LinearSolveResult`. The first solve with a new
factorization checks the *true* relative residual ``|b - A x| / |b|``: a
singular or badly conditioned matrix is reported there, as a flag and never
as a silently wrong answer; later solves with the same factors check that
the answer is finite (the residual of a backward-stable solve with good
factors stays at round-off, and recomputing it would cost as much as the
solve). CG's residual is recomputed at every solve: its own recursive
residual can drift from the true one.
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack

from ..compiled import blas_on_one_thread, chunk_bounds, kernels, parallel_kernels

#: Relative residual above which a direct solve is reported as failed
#: (a singular or badly conditioned matrix; round-off alone stays far below).
DIRECT_RESIDUAL_LIMIT = 1e-8
#: The most floating-point work SuperLU may be given where CG did not converge, as bounded by the
#: envelope of the matrix in reverse Cuthill-McKee order (``sum of each row's width squared``, an
#: upper bound of an LU without pivoting): about the default work limit's half minute. Measured
#: 2026-12-17: ``cloth:100`` 5.5e9 (SuperLU about 1 s), a random graph of 2 000 particles and
#: 10 000 springs 3.6e10 (SuperLU 12.6 s, fill 118x), one of 20 000 and 100 000 springs some 1000x
#: that (it ran for more than 5 minutes, issue 26). Past it the solve fails with the reason.
FALLBACK_FLOP_LIMIT = 1e11


class LinearSolveResult(NamedTuple):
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
        True relative residual ``|b - A x|_2 / |b|_2`` when it was computed,
        0 otherwise (later solves with checked factors).
    method : str
        Which solve ran (a :class:`~integrator.linalg.policies.LinearSolve` value).
    fell_back : bool
        CG did not converge and SuperLU finished the solve (``x`` is SuperLU's).
    """

    x: np.ndarray
    converged: bool
    iterations: int
    residual: float
    method: str
    fell_back: bool = False
    #: why the solve was given up, where it says more than its numbers
    reason: str = ""

    def describe(self) -> str:
        solver = f"{self.method} then sparse_lu" if self.fell_back else self.method
        return (
            f"{solver} solve {'converged' if self.converged else 'did not converge'}: "
            f"{self.iterations} iterations, relative residual {self.residual:.3e}"
        ) + (f"; {self.reason}" if self.reason else "")


def relative_residual(A, x: np.ndarray, b: np.ndarray) -> float:
    """Return ``|b - A x|_2 / |b|_2``, or ``|A x|_2`` when ``b`` is zero."""
    r = b - A @ x
    b_norm = np.linalg.norm(b)
    r_norm = np.linalg.norm(r)
    if not np.isfinite(r_norm):
        return float("inf")
    return float(r_norm / b_norm) if b_norm > 0 else float(r_norm)


def _failed(n: int, method: str) -> LinearSolveResult:
    return LinearSolveResult(np.full(n, np.nan), False, 0, float("inf"), method)


class _Direct:
    """Shared solve logic of the direct factorizations: residual check on the first solve."""

    method = ""

    def __init__(self, matrix, n: int, singular: bool):
        self.matrix, self.n, self.singular = matrix, n, singular
        self._checked = False

    def _substitute(self, b: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def solve(self, b: np.ndarray) -> LinearSolveResult:
        if self.singular:
            return _failed(self.n, self.method)
        x = self._substitute(b)
        if not np.all(np.isfinite(x)):
            return LinearSolveResult(x, False, 0, float("inf"), self.method)
        if self._checked:
            return LinearSolveResult(x, True, 0, 0.0, self.method)
        residual = relative_residual(self.matrix, x, b)
        converged = residual <= DIRECT_RESIDUAL_LIMIT
        # An ill-conditioned matrix fails here and every later solve would too: remember it.
        self._checked, self.singular = converged, not converged
        return LinearSolveResult(x, converged, 0, residual, self.method)


class DenseLU(_Direct):
    """LU with partial pivoting of a dense matrix (LAPACK ``dgetrf``)."""

    method = "dense"

    def __init__(self, matrix: np.ndarray):
        dense = np.array(matrix, dtype=float, order="F")
        self.lu, self.pivots, info = lapack.dgetrf(dense)
        super().__init__(dense, dense.shape[0], info != 0)

    def _substitute(self, b):
        x, _ = lapack.dgetrs(self.lu, self.pivots, b)
        return x


class BandedLU(_Direct):
    """LU with partial pivoting of a band matrix (LAPACK ``dgbtrf``).

    Parameters
    ----------
    bands : ndarray, shape (2 lower + upper + 1, n)
        LAPACK's factorization storage: row ``lower + upper + i - j`` of
        column ``j`` holds ``A[i, j]``, the first ``lower`` rows are room for
        the fill-in of pivoting (see :class:`BandLayout`).
    matrix : the same matrix in a form with ``@`` (for the residual check)
    """

    method = "banded"

    def __init__(self, bands: np.ndarray, lower: int, upper: int, matrix):
        self.lower, self.upper = lower, upper
        self.lu, self.pivots, info = lapack.dgbtrf(bands, lower, upper, overwrite_ab=1)
        super().__init__(matrix, bands.shape[1], info != 0)

    def _substitute(self, b):
        x, _ = lapack.dgbtrs(self.lu, self.lower, self.upper, b, self.pivots)
        return x


class SparseLU(_Direct):
    """SuperLU factors of a sparse matrix."""

    method = "sparse_lu"

    def __init__(self, matrix):
        csc = sp.csc_matrix(matrix)
        try:
            self.factors = spla.splu(csc)
            singular = False
        except RuntimeError:  # SuperLU: "Factor is exactly singular"
            self.factors, singular = None, True
        super().__init__(csc, csc.shape[0], singular)

    def _substitute(self, b):
        return self.factors.solve(b)


class BandLayout:
    """Where each stored entry of a fixed CSR structure goes in LAPACK's band storage.

    Computed once per sparsity pattern, so a step turns the matrix values
    into the band with one indexed store instead of a sparse-to-dense
    conversion.
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, n: int):
        rows = np.repeat(np.arange(n), np.diff(indptr))
        offsets = rows - indices  # > 0 below the diagonal
        self.n = n
        self.lower = max(int(offsets.max()), 0) if offsets.size else 0
        self.upper = max(int(-offsets.min()), 0) if offsets.size else 0
        self.rows = 2 * self.lower + self.upper + 1
        # LAPACK reads the band column by column (Fortran order): entry (i, j)
        # sits at row lower + upper + i - j of column j.
        self.flat_index = indices * self.rows + (self.lower + self.upper + offsets)

    @property
    def width(self) -> int:
        """Diagonals in the band, ``lower + upper + 1``."""
        return self.lower + self.upper + 1

    def bands(self, values: np.ndarray) -> np.ndarray:
        """The band storage (with fill-in room) of the matrix with these CSR values, Fortran-ordered."""
        bands = np.zeros((self.rows, self.n), order="F")
        bands.T.reshape(-1)[self.flat_index] = values  # .T of a Fortran array is C-contiguous: a view
        return bands


def band_layout_of(matrix) -> BandLayout | None:
    """The band layout of a CSR matrix in canonical form (sorted, no duplicates), else None."""
    if not sp.issparse(matrix) or matrix.format != "csr":
        return None
    if not matrix.has_canonical_format:
        matrix.sum_duplicates()
    return BandLayout(matrix.indptr, matrix.indices, matrix.shape[0])


#: A linearized implicit Euler step's CG solve may err by this fraction of the step's own error
#: (:class:`StepErrorMemory`, and its compiled twin :func:`integrator.kernels.cg.jacobi_cg`): a tenth keeps
#: the result within the method's error of a tight solve (tests/test_kernels.py) while CG stops as soon
#: as it is there.
CG_LOCAL_ERROR_FRACTION = 0.1
#: ... and stops no later than at this relative residual: the step's error is measured over every mode,
#: and a stiff scene's fast modes (which implicit Euler damps, changing ``dv`` a lot from step to step)
#: would otherwise let CG leave its error in the slow ones that matter (a stiff 30-particle chain at
#: h = 10 ms: half the method's own error at 0.1 without this bound; tests/test_steppers.py).
CG_LOOSEST_RTOL = 1e-6
#: A Newton correction's CG solve (:class:`CorrectionTolerance`) stops at this fraction of its right-hand side,
#: the residual of implicit Euler's equations at the refused step: an inexact Newton step with forcing term
#: ``eta`` leaves a residual of at most ``eta`` of that plus the quadratic term (Eisenstat and Walker 1996),
#: which was 0.06-0.09 of it on the falling cloths (tests/test_refused_step_correction.py). Measured on the
#: falling cloth from flat at 1/60 s (2026-12-18): at ``cloth:100`` the corrections took 4-5 CG iterations
#: at 1e-3 and 3 at 1e-2 instead of 11-13 at 1e-6; at ``cloth:316`` 1e-2 let a correction be refused (and the
#: step halved) that 1e-3 and 1e-6 passed, the handle 2.5 cm from 1e-6's after five steps, 1e-3's 1 mm.
NEWTON_FORCING = 1e-3


class SolveMemory(NamedTuple):
    """CG's last solutions (at most two, the newest last) of a fixed-step implicit Euler interval and the ``tau`` of
    each: what the next interval's first solves start from and measure the step's error by.

    An interval starts with the memory its caller gives (:func:`integrator.stepping.execute.advance`'s
    ``solve_memory``, the last interval's :attr:`~integrator.stepping.execute.AdvanceResult.solve_memory`)
    or none; without it the first two substeps of every interval solve to CG's ``rtol`` from a cold start,
    which is every substep where a communication step takes one (1.4x the iterations on a falling
    ``cloth:30`` at ``h = H = 0.01 s``).
    """

    taus: tuple
    solutions: tuple

    def checked(self, free: int) -> "SolveMemory":
        """This memory, if it holds one or two solutions of ``free`` unknowns, each with its ``tau``.

        Raises
        ------
        ValueError
            Naming what it holds.
        """
        if len(self.taus) != len(self.solutions) or not 1 <= len(self.taus) <= 2 or any(
                np.shape(solution) != (free,) for solution in self.solutions):
            raise ValueError(f"`solve_memory` must hold one or two solutions of the scene's {free} free dofs, each "
                             f"with its tau, got {len(self.taus)} taus and shapes "
                             f"{[np.shape(solution) for solution in self.solutions]}")
        return self


class StepErrorMemory:
    """CG's last two solutions, for a solve only as exact as implicit Euler's step.

    The numpy twin of the kernels' ``cg_memory`` (:func:`integrator.kernels.cg.jacobi_cg` says why):
    with two solutions of the same ``tau`` remembered, a solve may stop at ``|r| <= scale |dv_n - dv_(n-1)|``
    where that is looser than ``rtol |b|`` (but no looser than ``CG_LOOSEST_RTOL |b|``); ``scale`` is
    ``CG_LOCAL_ERROR_FRACTION`` times half the lightest free mass. Two of other ``tau`` (a step redone in halves,
    the step after them) measure the error by their mean accelerations ``a = x / tau``, as
    ``2 tau^2 / (tau_n + tau_(n-1)) |a_n - a_(n-1)|`` in place of ``|dv_n - dv_(n-1)|`` (:meth:`floor`). A solve
    starts from their extrapolation, or from the newest scaled to ``tau``; under the multigrid from their
    combination nearest its solution (:meth:`start`). Made for each interval (:func:`integrator.stepping.execute.advance`) from the caller's
    :class:`SolveMemory` (``start``), if any; :meth:`kept` is what it leaves the next one.
    """

    def __init__(self, scale: float, start: SolveMemory | None = None):
        self.scale = scale
        # (tau, solution), the newest last
        self.solutions: list[tuple[float, np.ndarray]] = [] if start is None else list(zip(start.taus,
                                                                                          start.solutions))

    def kept(self) -> SolveMemory | None:
        """What the next interval starts from (None: nothing solved yet)."""
        if not self.solutions:
            return None
        taus, solutions = zip(*self.solutions)
        return SolveMemory(tuple(taus), tuple(solutions))

    def floor(self, tau: float, norm_b: float) -> float:
        """The ``atol`` of a solve at ``tau`` of a right-hand side of norm ``norm_b`` (0: to CG's ``rtol``)."""
        if len(self.solutions) < 2:
            return 0.0
        (older_tau, older), (newest_tau, newest) = self.solutions
        if older_tau == newest_tau == tau:
            error = float(np.linalg.norm(newest - older))
        else:
            error = 2.0 * tau * tau / (newest_tau + older_tau) * float(np.linalg.norm(newest / newest_tau
                                                                                       - older / older_tau))
        return min(self.scale * error, CG_LOOSEST_RTOL * norm_b)

    def start(self, tau: float, b: np.ndarray, product, nearest: bool = False):
        """``(x0 or None, atol)`` for a solve of ``A x = b`` at ``tau`` (``product``: ``A``'s): :meth:`floor`, and for
        ``x0`` the extrapolation of two solutions of this ``tau``, else the newest scaled to ``tau`` (the compiled
        twin's start); ``nearest``: the combination of the remembered solutions nearest ``A^-1 b`` in ``A``'s energy
        norm instead (:func:`nearest_in_energy`), for CG preconditioned by the multigrid.

        That span holds the extrapolation, the newest solution scaled and zero, so no start of theirs is nearer
        the solution in the norm CG minimizes; it costs a product per solution. On the falling ``cloth:100`` the
        extrapolation's residual was 3-7 times ``|b|`` (the fast modes change ``dv`` a lot from step to step and
        the matrix magnifies them), and this start saved 1-3 of the 15-21 multigrid CG iterations of a step (at
        ``cloth:40`` 124 instead of 138 in ten steps). Under Jacobi's preconditioner, whose CG takes hundreds of
        iterations, it took 0.3-9% more than the extrapolation (cloth:20 and cloth:30, 1 to 4 substeps, the
        compiled path): there the extrapolation stays."""
        atol = self.floor(tau, float(np.linalg.norm(b)))
        if not self.solutions:
            return None, atol
        if nearest:
            return nearest_in_energy([solution for _, solution in reversed(self.solutions)], b, product), atol
        newest_tau, newest = self.solutions[-1]
        if len(self.solutions) == 2 and self.solutions[0][0] == newest_tau == tau:
            return 2.0 * newest - self.solutions[0][1], atol
        return (newest if newest_tau == tau else (tau / newest_tau) * newest), atol

    def remember(self, tau: float, x: np.ndarray) -> None:
        self.solutions = [*self.solutions[-1:], (tau, x.copy())]


def nearest_in_energy(basis: list, b: np.ndarray, product) -> np.ndarray:
    """The combination of ``basis`` (one or two vectors, the newest first) nearest ``A^-1 b`` in ``A``'s norm: the Gram
    system ``[[u.Au, u.Aw], [w.Au, w.Aw]] c = [u.b, w.b]``; the newest alone where the two are all but parallel,
    zero where it has no energy."""
    images = [product @ vector for vector in basis]
    newest, image = basis[0], images[0]
    g11, b1 = float(newest @ image), float(newest @ b)
    if len(basis) == 2:
        older, older_image = basis[1], images[1]
        g12, g22, b2 = float(newest @ older_image), float(older @ older_image), float(older @ b)
        determinant = g11 * g22 - g12 * g12
        if g11 > 0.0 and determinant > 1e-12 * g11 * g22:
            return ((b1 * g22 - b2 * g12) * newest + (g11 * b2 - g12 * b1) * older) / determinant
    return (b1 / g11) * newest if g11 > 0.0 else np.zeros_like(newest)


class CorrectionTolerance:
    """The CG tolerance of a Newton correction's solve, in :class:`StepErrorMemory`'s place: ``NEWTON_FORCING`` of
    its own right-hand side, from zero, remembering nothing.

    A correction of a step the guard refused (:meth:`integrator.methods.implicit_euler.LinearizedImplicitEuler.
    corrected`) is not a step's velocity change, so the memory's rule does not apply to it; solved to
    ``rtol`` (1e-10 by default) from zero it took twice a step's iterations on ``cloth:100``. Its right-hand
    side is the residual of implicit Euler's equations, and one Newton iteration needs that residual reduced
    only to about its own quadratic term (:data:`NEWTON_FORCING`). Only where the interval keeps a
    :class:`StepErrorMemory` (else every solve is to ``rtol``).
    """

    def start(self, tau: float, b: np.ndarray, product, nearest: bool = False):
        return None, NEWTON_FORCING * float(np.linalg.norm(b))

    def remember(self, tau: float, x: np.ndarray) -> None:
        """Nothing: the interval's memory is the steps'."""


class ConjugateGradientSolve:
    """Preconditioned conjugate gradients on one matrix, with an optional SuperLU fallback.

    The Jacobi diagonal or the multigrid preconditioner is made once, when the
    matrix is, and serves every solve with it (the stages of a step, the
    substeps of an extrapolation row). The multigrid is the scene's
    ``hierarchy()`` (a :class:`MultigridHierarchy`, its levels refreshed for
    this matrix) where the caller gives one, else pyamg's set-up for this
    matrix alone; a hierarchy reused unchanged from another step's matrix
    measured 5x the iterations. ``warm_start(b)`` gives an initial guess or None.

    Valid for symmetric positive definite matrices, which the Baraff-Witkin
    system ``M - h df/dv - h^2 df/dx`` is for springs under tension with
    symmetric damping (and always with the definite spring Jacobian). On
    other matrices CG may fail; the failure is reported through the flag and
    the true residual, or, with ``fallback``, the solve is finished by SuperLU
    and the result says so (``fell_back``).
    """

    def __init__(self, matrix, *, rtol: float, maxiter: int, multigrid: bool, fallback: bool, warm_start=None,
                 hierarchy=None, step_memory: StepErrorMemory | None = None, tau: float = 0.0):
        """``step_memory``: solve only as exactly as implicit Euler's step needs (:class:`StepErrorMemory`),
        this being the matrix at ``tau``."""
        self.step_memory, self.tau = step_memory, tau
        # (a BSR matrix of 3x3 blocks stays one: the multigrid's layout, its product as fast as CSR's)
        self.matrix = matrix if sp.issparse(matrix) and matrix.format == "bsr" else sp.csr_matrix(matrix)
        #: what CG multiplies: a matrix of 3x3 blocks through the compiled, threaded product (and then with
        #: OpenBLAS on one thread, :data:`integrator.compiled.blas_on_one_thread`)
        self._product = product_of(self.matrix)
        self._threaded = isinstance(self._product, BlockProduct) and parallel_kernels()
        self.n = self.matrix.shape[0]
        self.rtol, self.maxiter, self.fallback = rtol, maxiter, fallback
        self.method = "cg_amg" if multigrid else "cg"
        self.warm_start = warm_start
        diagonal = self.matrix.diagonal()
        # Jacobi needs a positive diagonal; an SPD matrix always has one.
        self.definite_diagonal = bool(np.all(diagonal > 0) and np.all(np.isfinite(diagonal)))
        self.preconditioner = None
        #: the multigrid, refreshed for this matrix before each solve: the scene's (``hierarchy()``, which
        #: is None where its spring graph's coarse levels would fill in), or this matrix's own
        self._hierarchy = None
        if multigrid and self.definite_diagonal:
            self._hierarchy = hierarchy() if hierarchy is not None else (
                MatrixMultigrid() if coarsening_stays_sparse(self.matrix) else None)
            if self._hierarchy is None:
                self.method = "cg"  # (Jacobi: a set-up that fills in does not end in bounded time)
        if self.definite_diagonal and self._hierarchy is None:
            self.preconditioner = sp.diags(1.0 / diagonal)
        self._lu = None

    def solve(self, b: np.ndarray) -> LinearSolveResult:
        result = self._cg(b)
        if result.converged or not self.fallback:
            return result
        if self._lu is None:
            work = envelope_flops(self.matrix)
            if work > FALLBACK_FLOP_LIMIT:
                return result._replace(reason=(
                    f"SuperLU was not tried: its factorization could take about {work:.2g} floating-point "
                    f"operations (the matrix's envelope), more than {FALLBACK_FLOP_LIMIT:g}; a matrix without "
                    "the structure of a chain or a mesh (springs between random particles) cannot be solved in "
                    "bounded time when CG fails on it"))
            self._lu = SparseLU(self.matrix)
        direct = self._lu.solve(b)
        return LinearSolveResult(direct.x, direct.converged, result.iterations, direct.residual, self.method,
                                 fell_back=True)

    def _cg(self, b: np.ndarray) -> LinearSolveResult:
        if not self.definite_diagonal:
            return _failed(self.n, self.method)
        x0 = self.warm_start(self.matrix, b) if self.warm_start is not None else None
        atol = 0.0
        if self.step_memory is not None:
            guess, atol = self.step_memory.start(self.tau, b, self._product, nearest=self._hierarchy is not None)
            x0 = guess if guess is not None else x0
        if self._hierarchy is not None:  # (refreshed again if another matrix used it since)
            self.preconditioner = self._hierarchy.preconditioner(self.matrix)
        compiled = self._hierarchy.compiled if self._hierarchy is not None else None
        if compiled is not None:
            norm_b = float(np.linalg.norm(b))
            x, iterations, converged = compiled.solve(b, x0, max(self.rtol * norm_b, atol), self.maxiter)
            return self._result(b, x, converged, iterations, atol)
        iterations = 0

        def count(_xk):
            nonlocal iterations
            iterations += 1

        with blas_on_one_thread if self._threaded else contextlib.nullcontext():
            x, info = spla.cg(self._product, b, x0=x0, rtol=self.rtol, atol=atol, maxiter=self.maxiter,
                              M=self.preconditioner, callback=count)
        return self._result(b, x, info == 0, iterations, atol)

    def _result(self, b: np.ndarray, x: np.ndarray, stopped: bool, iterations: int, atol: float) -> LinearSolveResult:
        """The solve's result: converged where CG ``stopped`` at its target and the true residual is there too."""
        residual = relative_residual(self._product, x, b)
        # A little slack over the target: the recursive residual CG stops on and the
        # true residual differ by round-off.
        norm_b = float(np.linalg.norm(b))
        target = max(self.rtol, atol / norm_b) if norm_b > 0 else self.rtol
        converged = bool(stopped and np.all(np.isfinite(x)) and residual <= 10 * target)
        if converged and self.step_memory is not None:
            self.step_memory.remember(self.tau, x)
        return LinearSolveResult(x, converged, iterations, residual, self.method)


def envelope_flops(matrix) -> float:
    """``sum_i w_i^2`` over the rows' widths ``w_i`` (diagonal to the first nonzero) of ``matrix`` in reverse
    Cuthill-McKee order: a bound of the work of an LU without pivoting, in O(nonzeros)."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    csr = sp.csr_matrix(matrix)
    order = reverse_cuthill_mckee(csr, symmetric_mode=True)
    permuted = csr[order][:, order].tocsr()
    n = permuted.shape[0]
    rows = np.repeat(np.arange(n), np.diff(permuted.indptr))
    first = np.arange(n)  # (the diagonal at the latest: an empty row has width 0)
    np.minimum.at(first, rows, permuted.indices)
    widths = (np.arange(n) - first).astype(float)
    return float(np.dot(widths, widths))


def _multigrid(matrix):
    """pyamg's smoothed aggregation as a V-cycle preconditioner, the three translations as near-null space.

    The translations are the near-null space of a 3-D particle system's
    stiffness (when ``n`` is a multiple of 3); without them the coarse
    levels cannot represent rigid motions and the iteration count grows.
    """
    import pyamg  # only large scenes need it, and it takes 0.3 s to import

    n = matrix.shape[0]
    hierarchy = _reproducibly(pyamg.smoothed_aggregation_solver, matrix, B=_translations(n),
                              strength=("symmetric", {"theta": 0.0}), max_coarse=500)
    return hierarchy.aspreconditioner(cycle="V")


#: The seed of pyamg's set-up (:func:`_reproducibly`).
MULTIGRID_SEED = 0


def _reproducibly(setup, *args, **options):
    """``setup(*args, **options)`` with numpy's global random state seeded by :data:`MULTIGRID_SEED` and restored
    after: pyamg's estimate of the spectral radius that scales the prolongator's smoothing starts from
    ``np.random.rand``, so that two runs of one scene had prolongators 3e-5 apart and their states differed
    in the last bits; the caller's own random state is left as it was."""
    state = np.random.get_state()
    np.random.seed(MULTIGRID_SEED)
    try:
        return setup(*args, **options)
    finally:
        np.random.set_state(state)


def _translations(n: int) -> np.ndarray | None:
    """The rigid translations of ``n / 3`` particles in 3-D, shape (n, 3) (None where ``n`` is not a multiple of 3)."""
    return np.kron(np.ones((n // 3, 1)), np.eye(3)) if n % 3 == 0 else None


#: Smoothed aggregation is built only where its first coarse level keeps the fine graph's sparsity: at most this
#: many of the fine level's nonzeros (cloth 0.09; random graphs of 20 000 particles 4.4-6.5: their coarse levels
#: are dense, and pyamg's set-up of one ran for more than 100 s, issue 26) ...
COARSE_FILL_LIMIT = 0.5
#: ... checked only where the smoothed prolongator's rows reach at most this many aggregates two edges away
#: (cloth 6, random graphs 14-86): beyond, the check itself would cost what it guards against.
NEIGHBOURHOOD_LIMIT = 64


def coarsening_stays_sparse(graph) -> bool:
    """Whether smoothed aggregation on ``graph`` (a square sparse matrix; its pattern is what counts) gives a first
    coarse level within :data:`COARSE_FILL_LIMIT` of its nonzeros: the pattern of ``P^T G P`` with ``P = (I + G) T``
    the smoothed prolongator of pyamg's standard aggregation, computed on patterns in O(nonzeros x neighbourhood)."""
    from pyamg.aggregation.aggregate import standard_aggregation

    pattern = sp.csr_matrix(graph, dtype=float, copy=True)
    pattern.data[:] = 1.0
    pattern = (pattern + sp.eye(pattern.shape[0], format="csr")).tocsr()
    aggregates, _ = standard_aggregation(pattern)
    prolongator = pattern @ aggregates.tocsr().astype(float)
    reach = pattern @ prolongator
    if reach.nnz > NEIGHBOURHOOD_LIMIT * pattern.shape[0]:
        return False
    return (prolongator.T @ reach).nnz <= COARSE_FILL_LIMIT * pattern.nnz


class MatrixMultigrid:
    """pyamg's set-up for each matrix alone (where no kept :class:`MultigridHierarchy` applies): the same
    ``preconditioner(matrix)`` as the hierarchy's, made again when another matrix used it since."""

    #: (no compiled levels: scipy's CG with pyamg's V-cycle)
    compiled = None

    def __init__(self):
        self._matrix = self._operator = None

    def preconditioner(self, matrix):
        if self._matrix is not matrix:
            self._operator, self._matrix = _multigrid(matrix), matrix
        return self._operator


#: The smoother of :class:`MultigridHierarchy`, before and after the coarse correction: symmetric, so that the
#: V-cycle is a symmetric preconditioner, as CG needs (pyamg's ``rebuild_smoother`` drops the ``sweep``: the
#: smoothers are set again with ``change_smoothers`` instead). Levels of 3x3 blocks get the same sweep compiled
#: (:class:`BlockSmoother`); this one serves the others.
BLOCK_SMOOTHER = ("block_gauss_seidel", {"sweep": "symmetric"})


def is_block_matrix(matrix) -> bool:
    """Whether ``matrix`` is BSR of 3x3 blocks (a particle's), which the compiled kernels multiply and smooth."""
    return sp.issparse(matrix) and matrix.format == "bsr" and matrix.blocksize == (3, 3)


class BlockProduct(spla.LinearOperator):
    """A BSR matrix of 3x3 blocks as an operator whose product is compiled and runs its block rows on all the
    process's threads (:func:`integrator.kernels.multigrid.block_product`): about 2x scipy's on two cores at
    cloth:316, to the same bits whatever the thread count."""

    def __init__(self, matrix):
        super().__init__(dtype=float, shape=matrix.shape)
        self.matrix = matrix
        self._pattern = (matrix.indptr, matrix.indices, np.ascontiguousarray(matrix.data, dtype=float))
        self._kernel = kernels().block_product

    def _matvec(self, x):
        y = np.empty(self.shape[0])
        self._kernel(*self._pattern, np.ascontiguousarray(x, dtype=float).reshape(-1), y)
        return y


def product_of(matrix):
    """What multiplies as ``matrix`` does, fastest: a :class:`BlockProduct` of a matrix of 3x3 blocks, else itself."""
    return BlockProduct(matrix) if is_block_matrix(matrix) else matrix


#: The most chunks a block Gauss-Seidel sweep is split into, and the fewest block rows a chunk has
#: (:func:`sweep_chunks`). Chunks are swept in parallel, Jacobi between them; at cloth:316, 8 chunks on
#: two threads swept in 4.2 ms, one chunk in 7.3 ms.
SMOOTHER_CHUNKS = 8
MIN_CHUNK_ROWS = 1024


def sweep_chunks(rows: int) -> np.ndarray:
    """The block row bounds of a sweep's chunks: from the matrix's size alone, so that every thread count gives
    the same smoothing (at most :data:`SMOOTHER_CHUNKS`, each at least :data:`MIN_CHUNK_ROWS` rows)."""
    return chunk_bounds(rows, SMOOTHER_CHUNKS, MIN_CHUNK_ROWS)


class BlockSmoother:
    """A symmetric block Gauss-Seidel sweep (forward, then backward) on a BSR matrix of 3x3 blocks: pyamg's
    ``BLOCK_SMOOTHER``, compiled (:mod:`integrator.kernels.multigrid`, about 4x faster), as a level's
    ``presmoother`` and ``postsmoother``. The diagonal blocks are inverted once, for the matrix it is made for.

    ``chunks`` (:func:`sweep_chunks` by default) splits the rows into parts swept in parallel, Gauss-Seidel
    inside each and Jacobi between them; ``[0, rows]`` is pyamg's sweep exactly."""

    def __init__(self, matrix, chunks: np.ndarray | None = None):
        self._kernels = kernels()
        self._pattern = (matrix.indptr, matrix.indices, matrix.data)
        rows = matrix.shape[0] // 3
        #: the diagonal blocks' inverses and the sweep's chunks (:class:`CompiledMultigrid` sweeps with them too)
        self.inverse = np.empty((rows, 3, 3))
        self._kernels.inverse_diagonal_blocks(*self._pattern, self.inverse)
        self.chunks = sweep_chunks(rows) if chunks is None else np.asarray(chunks, dtype=np.int64)
        self._before = np.empty(matrix.shape[0])  # (the sweep's work space: x before it)

    def __call__(self, A, x, b):
        """Smooth ``x`` in place (pyamg's smoother signature; ``A`` is the matrix this one was made for)."""
        flat = x.reshape(-1)  # (a view: pyamg's vectors are contiguous)
        right = np.ascontiguousarray(b, dtype=float).reshape(-1)
        sweep = self._kernels.block_gauss_seidel
        sweep(*self._pattern, self.inverse, flat, self._before, right, self.chunks, True)
        sweep(*self._pattern, self.inverse, flat, self._before, right, self.chunks, False)


#: A Galerkin product's block rows per parallel chunk, at least (fewer rows: one chunk, serial).
GALERKIN_CHUNK_ROWS = 64


class GalerkinProduct:
    """A level's coarse matrix ``R A P`` for each new ``A``: scipy's product finds the patterns of ``A P`` and
    ``R A P`` once for ``A``'s pattern (and multiplies wherever a factor is not of 3x3 particles' blocks), the
    values are computed on them (:func:`integrator.kernels.multigrid.block_matrix_product`, ``A P`` and then ``R (A P)``,
    on all threads).

    ``R`` and ``P`` are the hierarchy's, fixed for the scene, and a scene's matrices share their pattern, so
    the patterns of ``A P`` and ``R A P`` do not change from step to step; scipy finds them anew for every
    product (at cloth:100 24 ms of a level's 26 ms, about a hundred products of the finest matrix, each
    step and each Newton correction).
    """

    def __init__(self, R, P):
        self.R, self.P = R, P
        self._pattern = None  # A's (indptr, indices) the kept patterns were found for
        self._AP = self._RAP = self._chunks = None

    def __call__(self, A):
        R, P = self.R, self.P
        if not (is_block_matrix(A) and is_block_matrix(R) and is_block_matrix(P)):
            product = R @ A @ P
            return sp.bsr_matrix(product, blocksize=(3, 3)) if product.shape[0] % 3 == 0 else product.tocsr()
        if self._pattern is None or not (np.array_equal(self._pattern[0], A.indptr)
                                         and np.array_equal(self._pattern[1], A.indices)):
            # (scipy's products of the patterns, all ones, so that no block cancels out and is left out; the
            # values are the kernel's on every matrix, so that a V-cycle is the same function of its matrix
            # at its hierarchy's first refresh as at any other)
            self._AP = _ones(_ones(A) @ _ones(P))
            self._RAP = _ones(_ones(R) @ self._AP)
            self._pattern = (A.indptr.copy(), A.indices.copy())
            # (each coarse matrix shares these: read-only, so that nothing prunes the pattern the kernel writes by)
            for kept in (self._AP, self._RAP):
                kept.indices.flags.writeable = kept.indptr.flags.writeable = False
            # (the products' parallel chunks of block rows; their bits do not depend on them)
            self._chunks = [chunk_bounds(kept.shape[0] // 3, SMOOTHER_CHUNKS, GALERKIN_CHUNK_ROWS)
                            for kept in (self._AP, self._RAP)]
        multiply = kernels().block_matrix_product
        (AP, RAP), (AP_chunks, RAP_chunks) = (self._AP, self._RAP), self._chunks
        multiply(A.indptr, A.indices, np.ascontiguousarray(A.data), P.indptr, P.indices, P.data,
                 AP.indptr, AP.indices, AP.data, AP.shape[1] // 3, AP_chunks)
        values = np.empty_like(RAP.data)
        multiply(R.indptr, R.indices, R.data, AP.indptr, AP.indices, AP.data,
                 RAP.indptr, RAP.indices, values, RAP.shape[1] // 3, RAP_chunks)
        return sp.bsr_matrix((values, RAP.indices, RAP.indptr), shape=RAP.shape)


def _ones(matrix):
    """A BSR matrix of 3x3 blocks with ``matrix``'s block pattern, every entry one (its own index arrays)."""
    matrix = sp.bsr_matrix(matrix, blocksize=(3, 3))
    return sp.bsr_matrix((np.ones_like(matrix.data), matrix.indices.copy(), matrix.indptr.copy()), shape=matrix.shape)


class CoarseSolve:
    """The coarsest level's solve: a dense Cholesky factorization of it, made at the first solve.

    That level is ``R A P`` of a definite ``A``, so definite itself; pyamg's default, the pseudo-inverse,
    costs an SVD (972 unknowns at cloth:316: seconds for each new matrix). Where round-off or an
    indefinite ``A`` (CG then fails anyway) leaves it not definite, the pseudo-inverse after all."""

    def __init__(self):
        self._cholesky = self._pseudo_inverse = None

    def __call__(self, A, b):
        import scipy.linalg

        if self._cholesky is None and self._pseudo_inverse is None:
            dense = A.toarray()
            try:
                self._cholesky = scipy.linalg.cho_factor(dense)
            except np.linalg.LinAlgError:
                self._pseudo_inverse = scipy.linalg.pinv(dense)
        if self._cholesky is not None:
            return scipy.linalg.cho_solve(self._cholesky, b)
        return self._pseudo_inverse @ b


class CompiledMultigrid:
    """A refreshed hierarchy's levels as :func:`integrator.kernels.multigrid.multigrid_cg` takes them: each level's
    ``A``, ``R``, ``P``, diagonal inverses and sweep chunks in tuples, the coarsest level's Cholesky factor, and the
    work vectors. CG and its V-cycles then run in one compiled call per solve (:meth:`solve`); the same steps as
    the V-cycle in Python (:meth:`MultigridHierarchy.v_cycle`) and scipy's CG, to round-off (the coarsest solve's
    substitutions are the kernel's own)."""

    def __init__(self, levels, lower):
        smoothed = levels[:-1]

        def pattern(matrix):
            return (matrix.indptr.astype(np.int64), matrix.indices.astype(np.int64),
                    np.ascontiguousarray(matrix.data, dtype=float))

        structure = []
        for name in ("A", "R", "P"):
            triples = [pattern(getattr(level, name)) for level in smoothed]
            structure += [tuple(triple[part] for triple in triples) for part in range(3)]
        inverses = tuple(level.presmoother.inverse for level in smoothed)
        chunks = tuple(level.presmoother.chunks for level in smoothed)
        sizes = [level.A.shape[0] for level in smoothed]
        # each level's solution and right-hand side (the finest's: the V-cycle's result and argument), residual and
        # sweep copy
        self._xs, self._bs, residuals, befores = (tuple(np.zeros(size) for size in sizes) for _ in range(4))
        coarse = lower.shape[0]
        self._arguments = (*structure, inverses, chunks, lower, np.ascontiguousarray(lower.T), self._xs, self._bs,
                           residuals, befores, np.zeros(coarse), np.zeros(coarse))
        self._vectors = tuple(np.zeros(sizes[0]) for _ in range(3))  # CG's r, p, q
        self._kernels = kernels()

    @classmethod
    def of(cls, levels) -> "CompiledMultigrid | None":
        """The compiled levels of a refreshed hierarchy; None where a level is not of 3x3 blocks or its smoother is
        not :class:`BlockSmoother`, or the coarsest level is not definite (the Python V-cycle serves those)."""
        import scipy.linalg

        smoothed = levels[:-1]
        if not smoothed or not all(is_block_matrix(level.A) and is_block_matrix(level.R) and is_block_matrix(level.P)
                                   and isinstance(level.presmoother, BlockSmoother) for level in smoothed):
            return None
        try:
            lower = scipy.linalg.cholesky(levels[-1].A.toarray(), lower=True)
        except np.linalg.LinAlgError:
            return None
        return cls(levels, np.ascontiguousarray(lower))

    def v_cycle(self, b: np.ndarray) -> np.ndarray:
        """One V-cycle from zero for the finest level's ``b``."""
        self._bs[0][:] = b
        self._kernels.v_cycle(*self._arguments)
        return self._xs[0].copy()

    def solve(self, b: np.ndarray, x0: np.ndarray | None, atol: float, maxiter: int):
        """``(x, iterations, converged)``: CG from ``x0`` (None: zero) to ``|r| <= atol``, at most ``maxiter``
        iterations (:func:`integrator.kernels.multigrid.multigrid_cg`)."""
        if not np.any(b):  # (the solution is zero; CG's target |r| <= 0 would run to maxiter from another start)
            return np.zeros(b.shape), 0, True
        x = np.zeros(b.shape) if x0 is None else np.array(x0, dtype=float)
        iterations, converged = self._kernels.multigrid_cg(*self._arguments, np.ascontiguousarray(b, dtype=float), x,
                                                           float(atol), int(maxiter), *self._vectors)
        return x, int(iterations), bool(converged)


class MultigridHierarchy:
    """Smoothed aggregation set up once for a scene (other step sizes get its :meth:`sibling`), refreshed for
    each new matrix.

    The aggregates and prolongations come from ``surrogate``, the isotropic matrix ``M + tau^2 K``
    of the springs' stiffness along every axis alike (:meth:`from_springs`): it depends only on
    which particles are connected, so it does not age as the scene deforms, where a hierarchy
    built from one step's matrix went from 13 to 69 iterations in ten steps
    (docs/benchmarks.md). Each new matrix then sets level 0, the Galerkin products ``R A P`` of
    the coarser levels, the smoothers and the coarse solve (:class:`CoarseSolve`):
    about a fifth of pyamg's set-up from scratch. Particles are 3x3 blocks (BSR) throughout,
    smoothed by block Gauss-Seidel (compiled, :class:`BlockSmoother`) in a V-cycle of this
    class's own (:meth:`v_cycle`); the three translations are the near-null space.

    One hierarchy serves one matrix at a time: :meth:`preconditioner` refreshes it when it was
    last refreshed for another (a CG solve checks before each solve).
    """

    def __init__(self, surrogate):
        import pyamg  # only large scenes need it, and it takes 0.3 s to import

        blocked = sp.bsr_matrix(surrogate, blocksize=(3, 3))
        self._solver = _reproducibly(
            pyamg.smoothed_aggregation_solver, blocked, B=_translations(blocked.shape[0]),
            strength=("symmetric", {"theta": 0.0}), max_coarse=500, keep=True, presmoother=BLOCK_SMOOTHER,
            postsmoother=BLOCK_SMOOTHER)
        self._matrix = None  # the matrix the levels hold now
        self._operator = None
        self._galerkin = None  # each level's R A P, made at the first matrix (GalerkinProduct)
        #: the levels as the compiled CG takes them (:class:`CompiledMultigrid`), None where they cannot be
        self.compiled = None

    def sibling(self) -> "MultigridHierarchy":
        """A hierarchy on the same aggregates and prolongations, for the matrices of another ``tau``.

        pyamg's set-up is most of a hierarchy's cost (3.2 s for cloth:316), and a step redone in halves
        needs one for each new ``tau``. The prolongations carry over: the aggregates depend only on
        which particles are connected (every connection is strong), and the prolongator is smoothed
        with ``D^-1 A`` of the surrogate, which does not change with ``tau`` where ``tau^2 k`` is well
        above the masses and is close to the identity's where it is not, when CG needs few iterations
        whatever the preconditioner. On cloth:40, deformed, rtol 1e-10: 19, 17, 11 and 2 iterations at
        tau = h, h / 2, h / 8 and h / 128 (h = 1/60 s) with the hierarchy set up for each, and the same
        with the siblings of h's."""
        import copy

        twin = copy.copy(self)
        twin._solver = copy.copy(self._solver)
        twin._solver.levels = [copy.copy(level) for level in self._solver.levels]
        twin._matrix = twin._operator = twin._galerkin = twin.compiled = None
        return twin

    @classmethod
    def from_springs(cls, pairs, stiffness, mass_per_dof, free, tau: float) -> "MultigridHierarchy":
        """The hierarchy of ``M + tau^2 (L (x) I3)`` on the free dofs, ``L`` the springs' stiffness-weighted graph
        Laplacian (``pairs`` of particles, shape (s, 2); ``free``: the free dofs)."""
        particles = mass_per_dof.size // 3
        i, j = pairs[:, 0], pairs[:, 1]
        laplacian = sp.coo_matrix((np.concatenate([stiffness, stiffness, -stiffness, -stiffness]),
                                   (np.concatenate([i, j, i, j]), np.concatenate([i, j, j, i]))),
                                  shape=(particles, particles)).tocsr()
        full = sp.diags(mass_per_dof) + tau * tau * sp.kron(laplacian, sp.eye(3), format="csr")
        return cls(full.tocsr()[free][:, free])

    def preconditioner(self, matrix):
        """The V-cycle for ``matrix`` (CSR, the surrogate's size and particle layout), as a LinearOperator."""
        if self._matrix is not matrix:
            from pyamg.relaxation.smoothing import change_smoothers

            levels = self._solver.levels
            levels[0].A = sp.bsr_matrix(matrix, blocksize=(3, 3))
            if self._galerkin is None:
                self._galerkin = [GalerkinProduct(level.R, level.P) for level in levels[:-1]]
            for fine, coarse, galerkin in zip(levels[:-1], levels[1:], self._galerkin):
                coarse.A = galerkin(fine.A)
            # pyamg's smoother only where a level is not of 3x3 blocks (its set-up inverts the blocks too)
            compiled = [is_block_matrix(level.A) for level in levels[:-1]]
            smoothers = [None if is_compiled else BLOCK_SMOOTHER for is_compiled in compiled]
            change_smoothers(self._solver, smoothers, smoothers)
            for level, is_compiled in zip(levels[:-1], compiled):
                if is_compiled:
                    level.presmoother = level.postsmoother = BlockSmoother(level.A)
            self._solver.coarse_solver = CoarseSolve()
            #: each level's A, R and P as the V-cycle multiplies them (compiled where they are of 3x3 blocks)
            self._products = [(product_of(level.A), product_of(level.R), product_of(level.P)) for level in levels[:-1]]
            self.compiled = CompiledMultigrid.of(levels)
            n = matrix.shape[0]
            self._operator = spla.LinearOperator((n, n), matvec=lambda b: self.v_cycle(0, np.ravel(b)), dtype=float)
            self._matrix = matrix
        return self._operator

    def v_cycle(self, index: int, b: np.ndarray) -> np.ndarray:
        """One V-cycle from zero for level ``index``'s matrix and ``b``: pyamg's (``aspreconditioner``) without
        its residual norms before and after, which cost two products of the finest matrix per cycle."""
        levels = self._solver.levels
        if index == len(levels) - 1:
            return self._solver.coarse_solver(levels[index].A, b)
        level = levels[index]
        A, R, P = self._products[index]
        x = np.zeros_like(b)
        level.presmoother(level.A, x, b)
        x += P @ self.v_cycle(index + 1, R @ (b - A @ x))
        level.postsmoother(level.A, x, b)
        return x

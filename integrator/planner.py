"""One planner for the solve path: each scene pays only for what it needs.

:func:`plan` is the one place that chooses how an interval is advanced and
how its linear systems are solved; it returns a :class:`SolvePath`, whose
values are the strings the FMUs report in ``solver_path``. The thresholds
sit here, each with the measurement that chose it. The planner also owns the
caches those paths use (:class:`SolveCache`, one per system, dropped with
the system: a new scene or parameter makes a new system, the one place
derived data are invalidated).

The linear-solver *policies* a caller may pass (:class:`DirectSolver`,
:class:`ConjugateGradient`, :class:`AutoSolver`, the default) are options
for the planner, not solvers with their own choices: the factorizations
themselves are in :mod:`integrator.linear_algebra`.
"""

from __future__ import annotations

import enum
import importlib.util
import weakref

import numpy as np
import scipy.sparse as sp

from .linear_algebra import (
    BandedLU,
    BandLayout,
    ConjugateGradientSolve,
    DenseLU,
    LinearSolveResult,
    SparseLU,
    band_layout_of,
)


class SolvePath(str, enum.Enum):
    """How an interval was advanced, or how its linear systems were solved (``solver_path``)."""

    #: decoupled linear dynamics: all substeps as one affine map per dof (Python floats)
    CLOSED_FORM = "closed_form"
    #: a small coupled linear scene: the method's affine one-step map raised to the n-th power
    LTI_POWER = "lti_power"
    #: no linear solve (explicit methods)
    EXPLICIT = "explicit"
    #: the right-hand side was exactly zero (at rest in equilibrium): nothing solved
    AT_REST = "at_rest"
    DENSE = "dense"
    BANDED = "banded"
    SPARSE_LU = "sparse_lu"
    #: a linear scene's constant matrix, factorized once per step size and reused
    FACTORIZED_ONCE = "factorized_once"
    CG = "cg"
    CG_AMG = "cg_amg"
    CG_THEN_SPARSE_LU = "cg_then_sparse_lu"
    CG_AMG_THEN_SPARSE_LU = "cg_amg_then_sparse_lu"
    #: the whole interval in one compiled call (integrator.kernels), dense or banded LU inside
    COMPILED_DENSE = "compiled_dense"
    COMPILED_BANDED = "compiled_banded"
    #: banded with dim x dim particle blocks on three diagonals (chains): block LU inside
    COMPILED_BLOCK_TRIDIAGONAL = "compiled_block_tridiagonal"
    #: wide sparse systems (cloth): Jacobi-preconditioned CG inside, on the CSR matrix the kernel assembles
    COMPILED_CG = "compiled_cg"
    COMPILED_EXPLICIT = "compiled_explicit"

    def __str__(self) -> str:
        return self.value

    __format__ = str.__format__


# -- thresholds -------------------------------------------------------------------

#: Decoupled scenes with at most this many dofs take the closed form (a Python
#: loop per dof: cheaper than numpy below this size).
CLOSED_FORM_MAX_DOFS = 8
#: Coupled linear scenes up to this many dofs advance by a dense matrix power;
#: the augmented matrix has 2 ndof + 1 + dim rows, squared log2(n) times.
LTI_MAX_DOFS = 64
#: Up to this many dofs they do so when a communication step has at least
#: LTI_MIN_SUBSTEPS substeps, from the second interval with the same (step,
#: substeps): building the power (2 ndof + 1 + dim probing steps and about
#: 2 log2(n) dense products) then costs a few communication steps of
#: stepping, and every later one a single matrix-vector product instead of n
#: factorized solves (benchmarks/lti_power.py on the numpy path, 2026-12-12:
#: 880x-7500x at 66-384 dofs).
LTI_LARGE_MAX_DOFS = 384
LTI_MIN_SUBSTEPS = 32
#: Where the substeps would run compiled, a substep costs 4-21 us instead of
#: about 0.5 ms, and the power (10-270 ms to build at 30-384 dofs) pays back
#: only with many substeps, at any size: measured 2026-12-14, 1000 substeps
#: repay it in 2-14 communication steps, 32 substeps in 60-330, one substep
#: never (the matrix-vector product of a 63-dof scene, 34 us, is slower than
#: its compiled substep, 28 us).
LTI_MIN_SUBSTEPS_COMPILED = 512
#: Powered maps kept per system: (2 ndof + 4)^2 doubles each (4.8 MB at 384 dofs).
LTI_CACHE_ENTRIES = 32
#: Systems with at most this many unknowns are solved densely: LAPACK's dense
#: LU is then cheaper than building a band or SuperLU's data structures.
DENSE_SIZE_LIMIT = 64
#: Matrices whose band (lower + upper + 1 diagonals) is at most this wide are
#: solved by banded LU: measured 2.7x faster than SuperLU on chain:50 (band 11,
#: 147 unknowns: 0.13 against 0.36 ms) and cloth:6 (band 77, 102 unknowns), and
#: slower from cloth:20 (band 245) on. A chain's band stays 11 at any length,
#: so long chains stay banded (and exact) instead of going to CG.
BANDED_WIDTH_LIMIT = 96
#: Wider systems with more unknowns than this are solved by CG first (auto policy) ...
CG_MIN_SIZE = 1000
#: ... and from this size on with a multigrid preconditioner. Measured on the
#: stiff cloth (h = 1/60, rtol = 1e-8, definite spring Jacobian): at 3 000
#: unknowns Jacobi-CG took 35-45 ms against 110 ms for SuperLU and beat pyamg's
#: smoothed aggregation (setup 23 ms, then 44 iterations of 1.7 ms); Jacobi's
#: iteration count grows with the size and as the cloth deforms (30 000
#: unknowns: 350 at the second step, 1 300 by the tenth) while smoothed
#: aggregation stays at 70-80 (1.9 s against 2.9 s per solve; at 300 000
#: unknowns 11 s against 21 s, SuperLU minutes). A 3x3 block-Jacobi did no
#: better than Jacobi.
AMG_MIN_SIZE = 10_000
#: From this CG tolerance on, the kernels' Jacobi-CG is used also where the auto
#: policy would take multigrid: loose tolerances need few iterations and pyamg's
#: setup dominates. Measured at the falling cloth's second step (h = 1/60): 3e4
#: unknowns, rtol 1e-5: Jacobi 64 iterations, 53 ms, against AMG setup and
#: solve 340 ms; 3e5 unknowns, 1e-5: 0.93 s against 2.8 s; at 1e-8 AMG wins
#: there (3.2 s against Jacobi's 795 iterations, 8.1 s).
JACOBI_BEATS_AMG_RTOL = 1e-6
#: CG iterations before the auto policy gives up on CG for a solve (the stiff
#: 10^4-particle cloth converges in about 500; an indefinite system may never).
CG_MAX_ITERATIONS = 2000
#: Factorizations of a linear scene's constant matrix kept per system (one per step size).
MAX_CACHED_FACTORIZATIONS = 8


# -- linear-solver policies -------------------------------------------------------

class DirectSolver:
    """Policy: direct solves only (dense, banded or sparse LU, by the planner)."""

    kind = "direct"

    def cg_options(self, n: int):  # pragma: no cover - the planner never gives this policy a CG path
        raise ValueError("the direct policy has no CG options")

    def remember(self, result: LinearSolveResult) -> None:
        """Nothing to remember: direct solves need no warm start."""

    def solve(self, A, b: np.ndarray) -> LinearSolveResult:
        """Solve ``A x = b`` once, on the path the planner gives this matrix."""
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
        :func:`integrator.linear_algebra._multigrid`).
    """

    kind = "cg"

    def __init__(self, *, rtol: float = 1e-10, maxiter: int | None = None, preconditioner: str = "jacobi"):
        if not (np.isfinite(rtol) and rtol > 0):
            raise ValueError(f"`rtol` must be positive and finite, got {rtol!r}.")
        if preconditioner not in ("jacobi", "amg"):
            raise ValueError(f"`preconditioner` must be 'jacobi' or 'amg', got {preconditioner!r}.")
        self.rtol, self.maxiter, self.preconditioner = rtol, maxiter, preconditioner

    def cg_options(self, n: int) -> dict:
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

    def warm_start(self, A, b: np.ndarray):
        previous = self.previous_solution
        if previous is not None and previous.shape == b.shape and np.linalg.norm(b - A @ previous) < np.linalg.norm(b):
            return previous
        return None

    def cg_options(self, n: int) -> dict:
        return dict(rtol=self.rtol, maxiter=CG_MAX_ITERATIONS, multigrid=n >= AMG_MIN_SIZE, fallback=True,
                    warm_start=self.warm_start)

    def remember(self, result: LinearSolveResult) -> None:
        if self.keeps_warm_start and result.converged and result.iterations:
            self.previous_solution = result.x.copy()

    def solve(self, A, b: np.ndarray) -> LinearSolveResult:
        return solve_linear(A, b, self)


#: The policy when the caller names none: auto, without a warm start (stateless).
_DEFAULT_POLICY = AutoSolver(warm_start=False)


# -- the plan ---------------------------------------------------------------------

def plan(dynamics, state, method, *, step: float, substeps: int, stepwise: bool = False, solver=None,
         compiled: bool | None = None) -> SolvePath:
    """How to advance ``dynamics`` by ``substeps`` steps of ``step`` with ``method``.

    In order: ``CLOSED_FORM`` when the dynamics are decoupled and linear and
    the method has a linear one-step map; ``LTI_POWER`` for small (or
    mid-size, with many substeps, from the second such interval) linear
    coupled mass-spring scenes, and where the substeps would run compiled
    only with at least ``LTI_MIN_SUBSTEPS_COMPILED`` of them; the compiled interval (``COMPILED_DENSE``,
    ``COMPILED_BANDED``, ``COMPILED_EXPLICIT``) for mass-spring scenes whose
    matrix is dense or banded, with a method that has a kernel; otherwise
    stepping in Python, and the linear-solve path of every step
    (:func:`linear_path`). ``stepwise=True`` skips the closed form and the
    matrix power (they equal stepping up to round-off; the tests compare);
    ``compiled=False`` skips the kernels (the numpy reference they are tested
    against), ``None`` uses them when numba is installed.
    """
    if not stepwise and closed_form_applies(dynamics, method):
        return SolvePath.CLOSED_FORM
    kernel = compiled_path(dynamics, method, solver, compiled)
    if not stepwise and method.linear_map_available and dynamics.order == 2 and _lti_power_pays(
            dynamics.system, method, step, substeps, solver, stepping_compiled=kernel is not None):
        return SolvePath.LTI_POWER
    if kernel is not None:
        return kernel
    if method.explicit:
        return SolvePath.EXPLICIT
    if dynamics.order == 1:
        return first_order_path(dynamics, state, solver)
    return linear_path(dynamics.system, solver)


def closed_form_applies(dynamics, method) -> bool:
    """Whether ``method`` advances ``dynamics`` in closed form: decoupled linear dynamics, a linear one-step map.

    Dynamics stated in decoupled form (no ``system``, such as
    :class:`~integrator.particle.ParticleOnLineSecondOrder`) say so through
    ``decoupled_modes()``.
    """
    if not method.linear_map_available:
        return False
    system = getattr(dynamics, "system", None)
    if system is not None:  # a mass-spring system knows it is decoupled without building its modes' inputs
        return system.decoupled is not None
    return _stated_modes(dynamics) is not None


def _stated_modes(dynamics):
    """The modes a dynamics object states (``decoupled_modes()``, optional in its protocol), or None."""
    modes = getattr(dynamics, "decoupled_modes", None)
    return None if modes is None else modes()


def first_order_path(dynamics, X, solver=None) -> SolvePath:
    """The path of a first-order system's ``I - tau df/dX``: its size decides, or else its Jacobian at ``X``."""
    if policy_of(solver).kind != "cg" and dynamics.size <= DENSE_SIZE_LIMIT:
        return SolvePath.DENSE  # without evaluating the Jacobian (an advance plans once per call)
    return matrix_path(dynamics.jacobian(X), solver)


def compiled_path(dynamics, method, solver=None, compiled: bool | None = None) -> SolvePath | None:
    """The compiled path for a whole interval, or None (see :func:`plan`).

    Mass-spring scenes only (first-order systems are Python objects), methods
    that declare a kernel, and matrices the kernels factorize themselves
    (dense, banded): wide-band scenes keep SuperLU and CG (with pyamg's
    multigrid) on the numpy path. A CG policy keeps the numpy path too.
    """
    if compiled is False or dynamics.order != 2 or not method.compiled or policy_of(solver).kind == "cg":
        return None
    if compiled is None and not compiled_available():
        return None
    if method.explicit:
        return SolvePath.COMPILED_EXPLICIT
    mechanics = factorization_path(dynamics.system, solver)
    if mechanics in (SolvePath.CG, SolvePath.CG_AMG):
        policy = policy_of(solver)
        if mechanics is SolvePath.CG or policy.rtol >= JACOBI_BEATS_AMG_RTOL:
            return SolvePath.COMPILED_CG
        return None  # multigrid-preconditioned CG from Python
    if mechanics is SolvePath.DENSE:
        return SolvePath.COMPILED_DENSE
    if mechanics is SolvePath.BANDED:
        if solve_cache(dynamics.system).free_blocks_tridiagonal(dynamics.system):
            return SolvePath.COMPILED_BLOCK_TRIDIAGONAL
        return SolvePath.COMPILED_BANDED
    return None


def compiled_available() -> bool:
    """Whether numba is installed (it is a dependency; a stripped environment falls back to numpy)."""
    global _COMPILED_AVAILABLE
    if _COMPILED_AVAILABLE is None:
        _COMPILED_AVAILABLE = importlib.util.find_spec("numba") is not None
    return _COMPILED_AVAILABLE


_COMPILED_AVAILABLE: bool | None = None


def _lti_power_pays(system, method, step, substeps, solver, *, stepping_compiled: bool) -> bool:
    if not system.linear or system.ndof > LTI_LARGE_MAX_DOFS:
        return False
    if stepping_compiled and substeps < LTI_MIN_SUBSTEPS_COMPILED:
        return False
    if system.ndof <= LTI_MAX_DOFS:
        return True
    if substeps < LTI_MIN_SUBSTEPS:
        return False
    # mid-size: built at the second interval with this (step, substeps), so a host
    # that varies its step never pays for a power it uses once
    cache = solve_cache(system)
    # (the seen keys alone decide, so that a restored history, lti_history, decides the same)
    key = lti_key(system, method, solver, step, substeps)
    if key in cache.lti_seen:
        return True
    cache.lti_seen.add(key)
    return False


def lti_key(system, method, solver, step: float, substeps: int) -> tuple:
    """What decides the powered one-step map of ``system``: the key under which it is cached.

    The method, the policy's kind, the step and the substeps, and for a policy
    that may solve by CG the settings its CG solves get (:meth:`cg_options`:
    tolerance, iteration cap, preconditioner, fallback): the map is measured by
    stepping, so a CG policy of another tolerance measures another map and must
    not be handed this one. The warm start is left out: it is the policy's
    state, not a setting.
    """
    policy = policy_of(solver)
    settings = () if policy.kind == "direct" else tuple(
        (name, value) for name, value in sorted(policy.cg_options(system.pattern.n_free).items())
        if name != "warm_start")
    return (method, policy.kind, step, substeps, settings)


def lti_history(system) -> list:
    """The mid-size keys ``system``'s planner has seen once, as plain data (sorted lists of JSON scalars).

    They decide whether the next interval takes the matrix power, so an FMU's
    state carries them: a restored instance then decides as the original would.
    """
    return sorted([method.name, kind, step, substeps, [list(setting) for setting in settings]]
                  for method, kind, step, substeps, settings in solve_cache(system).lti_seen)


def restore_lti_history(system, history: list) -> None:
    """Make ``history`` (from :func:`lti_history`, already checked) the keys ``system``'s planner has seen."""
    from .methods import make_method  # (here: the methods import the planner, through linear_implicit)

    solve_cache(system).lti_seen = {
        (make_method(name), kind, step, substeps, tuple(tuple(setting) for setting in settings))
        for name, kind, step, substeps, settings in history}


def linear_path(system, solver=None) -> SolvePath:
    """The linear-solve path of a mass-spring ``system``'s implicit systems under the policy ``solver``.

    Decided once per system from its structure (free dofs, band of the
    free-dof pattern, constant Jacobians) and cached. A linear scene's
    constant matrix is factorized once per step and reused
    (``FACTORIZED_ONCE``) unless it is tiny or solved by CG.
    """
    return _linear_paths(system, solver)[0]


def factorization_path(system, solver=None) -> SolvePath:
    """The factorization behind :func:`linear_path` (``FACTORIZED_ONCE`` is banded or sparse LU)."""
    return _linear_paths(system, solver)[1]


def _linear_paths(system, solver) -> tuple[SolvePath, SolvePath]:
    policy = policy_of(solver)
    cache = solve_cache(system)
    paths = cache.linear_paths.get(policy.kind)
    if paths is None:
        size, width = system.pattern.n_free, cache.free_band_layout(system).width
        mechanics = _structure_path(size, width, policy.kind)
        reported = mechanics
        if system.linear and size > DENSE_SIZE_LIMIT and mechanics in (SolvePath.BANDED, SolvePath.SPARSE_LU):
            reported = SolvePath.FACTORIZED_ONCE
        paths = cache.linear_paths[policy.kind] = (reported, mechanics)
    return paths


def _structure_path(size: int, band_width: int, kind: str) -> SolvePath:
    if kind == "cg":
        return SolvePath.CG
    if size <= DENSE_SIZE_LIMIT:
        return SolvePath.DENSE
    if band_width <= BANDED_WIDTH_LIMIT:
        return SolvePath.BANDED
    if kind == "auto" and size >= CG_MIN_SIZE:
        return SolvePath.CG_AMG if size >= AMG_MIN_SIZE else SolvePath.CG
    return SolvePath.SPARSE_LU


def matrix_path(A, solver=None) -> SolvePath:
    """The path for one given matrix (first-order systems, standalone solves)."""
    policy = policy_of(solver)
    n = A.shape[0]
    if policy.kind == "cg":
        return SolvePath.CG
    if n <= DENSE_SIZE_LIMIT:
        return SolvePath.DENSE
    layout = band_layout_of(sp.csr_matrix(A)) if sp.issparse(A) else None
    width = layout.width if layout is not None else n
    return _structure_path(n, width, policy.kind)


def wants_definite_jacobian(n_free: int, band_width: int) -> bool:
    """Whether a scene's springs should use the definite Jacobian: when the default policy solves it by CG.

    CG needs a symmetric positive definite matrix, and the exact Jacobian of
    compressed springs (transverse term ``1 - L/l < 0``) or of moving damped
    springs (position derivative of the damping) is not one.
    """
    return _structure_path(n_free, band_width, "auto") in (SolvePath.CG, SolvePath.CG_AMG)


def policy_of(solver):
    """The policy ``solver`` stands for (``None``: auto, stateless)."""
    return _DEFAULT_POLICY if solver is None else solver


# -- factorizations ---------------------------------------------------------------

def factorize(path: SolvePath, A, solver=None, *, layout: BandLayout | None = None):
    """A factorization of the matrix ``A`` (CSR or dense) on ``path``; its ``solve(b)`` gives a result.

    ``layout`` is the band layout of ``A``'s CSR structure when the caller
    has it cached (banded path).
    """
    policy = policy_of(solver)
    if path is SolvePath.DENSE:
        return DenseLU(A.toarray() if sp.issparse(A) else A)
    if path is SolvePath.BANDED:
        csr = sp.csr_matrix(A)
        layout = layout if layout is not None else band_layout_of(csr)
        return BandedLU(layout.bands(csr.data), layout.lower, layout.upper, csr)
    if path in (SolvePath.SPARSE_LU, SolvePath.FACTORIZED_ONCE):
        return SparseLU(A)
    if path in (SolvePath.CG, SolvePath.CG_AMG):
        return ConjugateGradientSolve(A, **policy.cg_options(A.shape[0]))
    raise ValueError(f"no factorization for the solve path {path!r}")


def solve_linear(A, b: np.ndarray, solver=None) -> LinearSolveResult:
    """Solve ``A x = b`` once on the path the planner gives ``A``."""
    path = matrix_path(A, solver)
    result = factorize(path, A, solver).solve(b)
    policy_of(solver).remember(result)
    return result


# -- caches -----------------------------------------------------------------------

class SolveCache:
    """What the solve paths of one system keep between steps.

    * ``linear_paths``: the planned path (as reported, and its factorization) per policy kind;
    * ``factorizations``: a linear scene's constant free-dof matrix,
      factorized once per step ``tau`` (at most :data:`MAX_CACHED_FACTORIZATIONS`);
    * ``affine_powers``: powered one-step maps of small linear scenes
      (see :func:`integrator.closed_form.advance_linear_coupled`), and
      ``lti_seen``, the mid-size (step, substeps) keys seen once;
    * ``compiled``: the kernels' view of the system (integrator.compiled_stepping);
    * the band layout of the free-dof pattern.
    """

    def __init__(self):
        self.linear_paths: dict[str, tuple[SolvePath, SolvePath]] = {}
        self.factorizations: dict[float, object] = {}
        self.affine_powers: dict[tuple, np.ndarray] = {}
        self.lti_seen: set[tuple] = set()
        #: the compiled kernels' arrays of the system, per compiled path
        self.compiled: dict[tuple, tuple] = {}
        self._band_layout: BandLayout | None = None
        self._block_tridiagonal: bool | None = None

    def free_blocks_tridiagonal(self, system) -> bool:
        """Whether the free-dof matrix couples each particle only with its neighbours in the free numbering.

        Then its ``dim x dim`` particle blocks lie on three diagonals (a chain):
        the kernels' block LU, measured 2x faster than the pointwise band LU
        on ``chain:200``, applies.
        """
        if self._block_tridiagonal is None:
            pattern, dim = system.pattern, system.scene.dim
            rows = np.repeat(np.arange(pattern.n_free), np.diff(pattern.free_indptr))
            self._block_tridiagonal = bool(pattern.n_free > 0 and np.all(
                np.abs(rows // dim - pattern.free_indices // dim) <= 1))
        return self._block_tridiagonal

    def free_band_layout(self, system) -> BandLayout:
        if self._band_layout is None:
            pattern = system.pattern
            self._band_layout = BandLayout(pattern.free_indptr, pattern.free_indices, pattern.n_free)
        return self._band_layout

    def remember_power(self, key: tuple, powered: np.ndarray, small: bool) -> None:
        if len(self.affine_powers) >= (LTI_CACHE_ENTRIES if small else LTI_CACHE_ENTRIES // 8):
            self.affine_powers.clear()
        self.affine_powers[key] = powered

    def constant_factorization(self, tau: float, build):
        """The factorization for ``tau`` of a linear scene, built by ``build()`` at first use."""
        factors = self.factorizations.get(tau)
        if factors is None:
            if len(self.factorizations) >= MAX_CACHED_FACTORIZATIONS:
                self.factorizations.clear()
            factors = self.factorizations[tau] = build()
        return factors


_CACHES: "weakref.WeakKeyDictionary[object, SolveCache]" = weakref.WeakKeyDictionary()


def solve_cache(system) -> SolveCache:
    """The :class:`SolveCache` of ``system`` (made at first use, dropped with the system)."""
    cache = _CACHES.get(system)
    if cache is None:
        cache = _CACHES[system] = SolveCache()
    return cache

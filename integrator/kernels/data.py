"""What crosses the compiled boundary: status codes, storage kinds, and the named tuples of a scene,
its matrix layout and a method's coefficients.

numba types a ``typing.NamedTuple`` by its class and fields and reads its fields by name at no cost,
so nothing here is read by position. The bridge (:mod:`integrator.stepping.compiled`) builds these
tuples from the classes of the loaded kernel package (:func:`integrator.compiled.kernels`), the
same classes the compiled code and numba's cache index refer to.
"""

from typing import NamedTuple

import numpy as np

# -- statuses: the return code of an interval's kernel, OK or the first failure --------------------

OK = 0
#: a zero pivot: the implicit matrix is singular
SINGULAR = 1
#: the state became non-finite
NOT_FINITE = 2
#: adaptive stepping: the step fell below the minimum
STEP_TOO_SMALL = 3
#: adaptive stepping: more trials than allowed
TOO_MANY_STEPS = 4
#: fixed stepping: a piece still diverges after the last halving
DIVERGED = 5
#: conjugate gradients did not reach their tolerance (or the diagonal is not positive)
CG_FAILED = 6
#: the step is not physical (it created energy, or left its linearization: :mod:`.guard`)
NOT_PHYSICAL = 7
#: the conjugate-gradient iterations went past the interval's budget (``counters[CG_ITERATION_BUDGET]``)
WORK_EXCEEDED = 8

# -- storage kinds of the free dofs' implicit matrix (MatrixLayout.kind) ---------------------------

#: row-major ``n_free x n_free``
DENSE = 0
#: LAPACK's band factorization storage, Fortran order, ``2 lower + upper + 1`` rows
BANDED = 1
#: the particles' ``dim x dim`` blocks on three block diagonals, a copy and a fallback band
BLOCK_TRIDIAGONAL = 2
#: CSR values on the system's free pattern, then Jacobi-CG's work vectors
CSR = 3

# -- KernelScene.counters: what the kernels count for the caller -----------------------------------

#: conjugate-gradient iterations
CG_ITERATIONS = 0
#: stage solves whose conjugate gradients failed
CG_FAILURES = 1
#: set by the caller: the most conjugate-gradient iterations the interval may take (its share of
#: the work limit, :func:`integrator.stepping.execute.cg_iteration_budget`); checked after each step
CG_ITERATION_BUDGET = 2

# -- KernelScene.cg_memory: CG's memory of the last solutions, for a solve only as exact as the step --

#: set by the caller: the mass scale of the step's own error, ``fraction * (smallest free mass) / 2``
#: (0: every solve to ``rtol``; :func:`.cg.jacobi_cg`)
CG_LOCAL_ERROR = 0
#: how many solutions are remembered (0 to 2; set to 0 by the caller at an interval's start)
CG_REMEMBERED = 1
#: the ``tau`` of the newest and of the older remembered solution
CG_NEWEST_TAU = 2
CG_OLDER_TAU = 3
#: where the newest solution starts; the older follows it
CG_SOLUTIONS = 4
#: :data:`CG_LOCAL_ERROR` while a Newton correction solves (:func:`.rosenbrock.implicit_euler_correction`): to
#: ``loosest |b|`` from zero, remembering nothing (the numpy twin's ``CorrectionTolerance``)
CG_CORRECTION = -1.0


class CGSettings(NamedTuple):
    """Jacobi-CG's stopping rule: the recursive residual below ``rtol |b|``, at most ``max_iterations``; a
    solve only as exact as the step (:func:`.cg.jacobi_cg`) stops no later than at ``loosest |b|``, a Newton
    correction's at ``forcing |b|``."""

    rtol: float
    max_iterations: int
    loosest: float
    forcing: float


class GuardLimits(NamedTuple):
    """What a step may do before it is refused (:data:`integrator.stepping.guard.ENERGY_GAIN_LIMIT`, ``LINEARIZATION_LIMIT``)."""

    energy_gain: float
    linearization: float


class KernelScene(NamedTuple):
    """A mass-spring scene as plain arrays, with the index of every Jacobian entry in the matrix storage.

    ``ndof = n_particles dim``; ``s`` springs, ``q`` penalty lines. A slot of -1 is an entry of a
    pinned dof (not in the free system).

    Attributes
    ----------
    pairs : ndarray of int64, shape (s, 2)
        The particles each spring joins.
    spring : ndarray, shape (s, 3)
        Stiffness, rest length and damping of each spring.
    line_particles : ndarray of int64, shape (q,)
        The particle each penalty line holds.
    line_data : ndarray, shape (q, 2 dim + 1)
        A point of the line, its unit direction, its stiffness.
    mass : ndarray, shape (ndof,)
        Mass per dof.
    gravity : ndarray, shape (ndof,)
        The weight per dof, ``m g``.
    free_index : ndarray of int64, shape (ndof,)
        Each dof's row in the free system, -1 when pinned.
    dim : int
    loaded : ndarray of int64, shape (l,)
        The particles the drag pulls (the handle, or the force ports), in the drag's order.
    drive_springs : ndarray of int64
        The springs with a motion port's particle at an end, through which its driver does work
        (:func:`.guard.drive_work`; a pinned particle never moves).
    linear_damping : float
        ``f -= linear_damping v`` on every dof.
    definite : bool
        The springs' Jacobian is the definite approximation (see :func:`.forces.spring_blocks`).
    spring_slots : ndarray of int64, shape (s, 4, dim^2)
        Storage slot of each entry of a spring's blocks (ii, ij, ji, jj), row-major.
    diagonal_slots : ndarray of int64, shape (ndof,)
    line_slots : ndarray of int64, shape (q, dim^2)
    csr_indptr, csr_indices : ndarray of int64
        The free pattern (CSR storage only; else ``[0]`` and empty).
    cg_settings : CGSettings
    guard : GuardLimits
    counters : ndarray of int64, shape (3,)
        Written by the kernels, indexed by :data:`CG_ITERATIONS` and :data:`CG_FAILURES`; the
        caller's budget at :data:`CG_ITERATION_BUDGET`.
    cg_memory : ndarray, shape (4 + 2 n_free,) for CSR storage, else (4,)
        CG's last two solutions and their ``tau`` (:data:`CG_LOCAL_ERROR` .. :data:`CG_SOLUTIONS`).
    """

    pairs: np.ndarray
    spring: np.ndarray
    line_particles: np.ndarray
    line_data: np.ndarray
    mass: np.ndarray
    gravity: np.ndarray
    free_index: np.ndarray
    dim: int
    loaded: np.ndarray
    drive_springs: np.ndarray
    linear_damping: float
    definite: bool
    spring_slots: np.ndarray
    diagonal_slots: np.ndarray
    line_slots: np.ndarray
    csr_indptr: np.ndarray
    csr_indices: np.ndarray
    cg_settings: CGSettings
    guard: GuardLimits
    counters: np.ndarray
    cg_memory: np.ndarray


class MatrixLayout(NamedTuple):
    """Where the free dofs' matrix ``M - tau df/dv - tau^2 df/dx`` lives in one flat storage array.

    Attributes
    ----------
    kind : int
        :data:`DENSE`, :data:`BANDED`, :data:`BLOCK_TRIDIAGONAL` or :data:`CSR`.
    n_free : int
        Free dofs: the matrix is ``n_free x n_free``.
    lower, upper : int
        Bandwidths of the band storage (block tridiagonal: of its fallback band).
    size : int
        Length of the storage array.
    values : int
        How many of its first entries are the matrix itself where work space follows: the
        blocks (block tridiagonal: then their copy and the fallback band) or the CSR values
        (then CG's inverse diagonal and work vectors); 0 for dense and banded storage.
    dim : int
        The particles' block size.
    """

    kind: int
    n_free: int
    lower: int
    upper: int
    size: int
    values: int
    dim: int


class RosenbrockCoefficients(NamedTuple):
    """A Rosenbrock method in transformed form (:class:`integrator.methods.rosenbrock.RosenbrockTableau`).

    ``s`` stages, of which the first ``r`` make the solution.

    Attributes
    ----------
    a, c : ndarray, shape (s, s)
        Stage coefficients, zero on and above the diagonal.
    m : ndarray, shape (r,)
        Solution weights.
    e : ndarray, shape (s,)
        Error-estimate weights.
    gamma : float
    new_rate : ndarray of bool, shape (s,)
        Stage ``i`` evaluates the rate at its own point (else it reuses the last one).
    coupled : ndarray of bool, shape (s,)
        Stage ``i`` has a nonzero row of ``c``.
    filter_error : bool
        Pass the estimate through ``(I - gamma h J)^-1`` once more.
    error_order : int
        Order of the estimate's companion solution (the PI controller's exponent).
    guard : bool
        Fixed steps are checked with the estimate (its weights on the solution stages only).
    guard_limit : float
        A guarded step whose estimate exceeds this multiple of ``1 + |y0|`` is halved.
    corrects : bool
        A fixed step the guard refuses is corrected by one Newton iteration of implicit Euler's
        equations before it is halved (implicit Euler only: :func:`.rosenbrock.implicit_euler_correction`).
    """

    a: np.ndarray
    c: np.ndarray
    m: np.ndarray
    e: np.ndarray
    gamma: float
    new_rate: np.ndarray
    coupled: np.ndarray
    filter_error: bool
    error_order: int
    guard: bool
    guard_limit: float
    corrects: bool


class ButcherCoefficients(NamedTuple):
    """An explicit Runge-Kutta method (:class:`integrator.methods.runge_kutta.ButcherTableau`), ``s`` stages.

    Attributes
    ----------
    a : ndarray, shape (s, s)
    b : ndarray, shape (s,)
    e : ndarray, shape (s,)
        Weights of the embedded error estimate, ``b - b_hat``.
    error_order : int
    """

    a: np.ndarray
    b: np.ndarray
    e: np.ndarray
    error_order: int


class ExtrapolationSettings(NamedTuple):
    """The extrapolated Euler (:class:`integrator.methods.extrapolation.ExtrapolatedEuler`).

    Attributes
    ----------
    order : int
        Rows of a fixed-mode macro step.
    max_order, first_column : int
        The adaptive mode's highest column and the column it starts with.
    jacobian_work, factorization_work, substep_work : float
        Work of a macro step's parts, for the order choice.
    """

    order: int
    max_order: int
    first_column: int
    jacobian_work: float
    factorization_work: float
    substep_work: float


class EsdirkCoefficients(NamedTuple):
    """An ESDIRK method with Newton-solved stages (:class:`integrator.methods.esdirk.EsdirkMethod`), ``s`` stages.

    Attributes
    ----------
    a : ndarray, shape (s, s)
        The full Butcher matrix (row 0 zero: the explicit first stage), ``gamma`` on the diagonal.
    e : ndarray, shape (s,)
        ``b - d``: the weights of the error estimate.
    gamma : float
    max_iterations : int
        Newton iterations of a stage before the step fails.
    fixed_tolerance : float
        Fixed steps: a stage has converged when every correction is at most this times ``1 + |Y|``.
    newton_fraction : float
        Adaptive steps: ... at most this fraction of the error tolerance times ``1 + |Y|``.
    divergence : float
        From the third iteration, a correction this many times the one before diverges.
    error_order : int
    """

    a: np.ndarray
    e: np.ndarray
    gamma: float
    max_iterations: int
    fixed_tolerance: float
    newton_fraction: float
    divergence: float
    error_order: int


class AdaptiveControl(NamedTuple):
    """An adaptive interval: its length, the step bounds, where the controller starts, when to give up.

    Attributes
    ----------
    interval, h_max, first_step : float
    error : float
        The PI controller's memory, the last accepted scaled error (0: none).
    order : int
        The extrapolation's column to try (0: its first column).
    tolerance : float
    min_step_fraction : float
        A rejected step below this fraction of the interval ends it.
    max_trials : int
    """

    interval: float
    h_max: float
    first_step: float
    error: float
    order: int
    tolerance: float
    min_step_fraction: float
    max_trials: int

"""One place decides how an interval is advanced: :func:`plan` returns a frozen :class:`Plan` and changes nothing.

A plan says how the interval advances (:class:`IntervalPath`: in closed form,
by a matrix power, or substep by substep), which linear solve each substep
runs (a :class:`~integrator.linalg.LinearSetup`, chosen by the system's
structure under the caller's policy), whether the substeps run in one
compiled call (:class:`Kernel`), which spring Jacobian and which assembly
the force evaluation uses, and the key under which a matrix power is cached
or remembered. :func:`integrator.stepping.execute.execute` carries it out
and reports what happened.

What must persist between plans is the caller's, passed in as plain data:
the intervals seen before (``history``, which decides when a mid-size linear
scene's matrix power pays) is read here and updated by the executor after a
successful interval.

The thresholds sit here; the measurements behind them are in
docs/benchmarks.md ("Solve-path thresholds"), the matrix power's in
``benchmarks/lti_power.py``.
"""

from __future__ import annotations

import enum
import importlib.util
from typing import NamedTuple

import numpy as np

from ..linalg.policies import LinearSetup, LinearSolve, cg_settings, policy_of
from ..methods.core import LinearCache, linear_setup, system_setup


class IntervalPath(str, enum.Enum):
    """How an interval is advanced."""

    #: decoupled linear dynamics: all substeps as one affine map per dof (Python floats)
    CLOSED_FORM = "closed_form"
    #: a small coupled linear scene: the method's affine one-step map raised to the n-th power
    LTI_POWER = "lti_power"
    #: substep by substep (fixed or adaptive), on the numpy path or in one compiled call
    STEPPING = "stepping"


class Kernel(str, enum.Enum):
    """The compiled interval (:mod:`integrator.kernels`) and the matrix storage inside it."""

    DENSE = "compiled_dense"
    BANDED = "compiled_banded"
    #: banded with dim x dim particle blocks on three diagonals (chains): block LU inside
    BLOCK_TRIDIAGONAL = "compiled_block_tridiagonal"
    #: wide sparse systems (cloth): Jacobi-preconditioned CG inside, on the CSR matrix the kernel assembles
    CG = "compiled_cg"
    EXPLICIT = "compiled_explicit"


# -- thresholds (measured: docs/benchmarks.md, "Solve-path thresholds") ----------------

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
#: factorized solves (benchmarks/lti_power.py).
LTI_LARGE_MAX_DOFS = 384
LTI_MIN_SUBSTEPS = 32
#: Where the substeps would run compiled, a substep costs microseconds instead
#: of about half a millisecond, and the power pays back only with many
#: substeps, at any size (the matrix-vector product of a 63-dof scene is
#: slower than its compiled substep).
LTI_MIN_SUBSTEPS_COMPILED = 512
#: Where the auto policy's direct solve is SuperLU (bands wider than
#: BANDED_WIDTH_LIMIT, below CG_MIN_SIZE unknowns), the kernels' banded LU up to
#: this band width: on cloth:8 (band 101) to cloth:18 (221, the widest the auto
#: policy solves directly) with k = 1e4 at h = 5 ms, implicit Euler's compiled
#: step took 477 against 1599 us and 12.3 against 13.4 ms, RODAS4's 614
#: against 2560 us and 12.7 against 14.5 ms (docs/benchmarks.md).
COMPILED_BANDED_WIDTH_LIMIT = 221
#: Scenes with at least this many springs assemble them with the compiled
#: kernel (integrator.compiled); below, numpy is fast enough and nothing compiles.
COMPILED_ASSEMBLY_MIN_SPRINGS = 5000


class Plan(NamedTuple):
    """How one interval is advanced: a value that can be printed and compared, made by :func:`plan`.

    Attributes
    ----------
    interval : IntervalPath
    step : float
        Fixed steps: the substep, s; adaptive: the largest step.
    substeps : int
        Fixed steps: how many; adaptive: 0.
    tolerance : float
        0: fixed steps; above: adaptive steps to this tolerance.
    linear : LinearSetup or None
        The linear solve of every substep (also of the steps that measure a
        matrix power) on the numpy path; None for explicit methods and the closed form.
    kernel : Kernel or None
        The substeps in one compiled call; None: on the numpy path.
    definite_jacobian, compiled_assembly : bool
        How the force Jacobians are evaluated (see
        :meth:`~integrator.model.system.MassSpringSystem.evaluate`).
    interval_key : tuple or None
        Plain data naming a linear interval (method, policy, step, substeps, CG
        settings): the matrix power's cache key, or, stepping a mid-size linear
        scene, the key the caller's history remembers so that the next such
        interval takes the power.
    """

    interval: IntervalPath
    step: float
    substeps: int
    tolerance: float = 0.0
    linear: LinearSetup | None = None
    kernel: Kernel | None = None
    definite_jacobian: bool = False
    compiled_assembly: bool = False
    interval_key: tuple | None = None

    @property
    def adaptive(self) -> bool:
        return self.tolerance > 0

    @property
    def compiled(self) -> bool:
        """Whether the substeps run in one compiled call."""
        return self.kernel is not None

    @property
    def remembers(self) -> tuple | None:
        """The key a successful execution adds to the caller's history (a mid-size scene stepped), or None."""
        return self.interval_key if self.interval is IntervalPath.STEPPING else None

    def on_numpy(self) -> "Plan":
        """The same plan without the compiled call: what runs when the kernels' CG gives up."""
        return self._replace(kernel=None)


def plan(dynamics, state, method, *, step: float, substeps: int, stepwise: bool = False, solver=None,
         compiled: bool | None = None, tolerance: float = 0.0, history=()) -> Plan:
    """How to advance ``dynamics`` from ``state`` with ``method``: ``substeps`` steps of ``step``, or adaptively.

    In order: ``CLOSED_FORM`` when the dynamics are decoupled and linear (a
    mass-spring system of at most :data:`CLOSED_FORM_MAX_DOFS` dofs) and the
    method has a linear one-step map; ``LTI_POWER`` for small (or mid-size,
    with many substeps, once ``history`` holds the interval) linear coupled
    mass-spring scenes, and where the substeps would run compiled only with
    at least :data:`LTI_MIN_SUBSTEPS_COMPILED` of them; otherwise stepping,
    compiled (a :class:`Kernel`) for mass-spring scenes whose matrix the
    kernels factorize (dense, banded, block tridiagonal, Jacobi-CG) with a
    method that has a kernel, else on the numpy path. ``tolerance > 0`` steps
    adaptively (``step`` the largest step): no closed form, no power.
    ``stepwise=True`` skips the closed form and the matrix power (they equal
    stepping up to round-off; the tests compare); ``compiled=False`` skips
    the kernels and the compiled assembly (the numpy reference they are
    tested against), ``None`` uses them when numba is installed. The springs
    take the definite Jacobian where the solve is CG (CG needs a symmetric
    positive definite matrix), unless the system was built with a choice.
    ``history``: the interval keys seen before (:attr:`Plan.remembers`);
    None: the mass-spring system's own (:func:`default_history`).
    Reads only; changes nothing.
    """
    system = getattr(dynamics, "system", None)
    if system is None:
        return _plan(dynamics, state, method, step, substeps, stepwise, solver, compiled, tolerance, history)
    # What a plan reads besides the system; the caller's history only where a linear scene could
    # take the matrix power, whose plans are therefore made anew each time.
    key = (dynamics.order, type(method), method.explicit, method.compiled, method.linear_map_available, id(solver),
           compiled, stepwise, step, substeps, tolerance)
    memory = system.derived(PlanMemory)
    found = memory.plans.get(key)
    if found is not None:
        return found[0]
    chosen = _plan(dynamics, state, method, step, substeps, stepwise, solver, compiled, tolerance, history)
    if not reads_history(system, method, stepwise, tolerance):
        memory.keep(key, chosen, solver)
    return chosen


class PlanMemory:
    """A system's plans, by what else they read (its derived data: a plan costs some 3 us to make,
    a sizeable part of a small chain's compiled interval)."""

    #: plans kept before all are forgotten (a host varying its step makes a new one per step size)
    MAX_PLANS = 256

    def __init__(self, system):
        self.plans: dict[tuple, tuple] = {}

    def keep(self, key: tuple, chosen: Plan, solver) -> None:
        if len(self.plans) >= self.MAX_PLANS:
            self.plans.clear()
        self.plans[key] = (chosen, solver)  # (the policy held: no other object can take its ``id``)


def reads_history(system, method, stepwise: bool, tolerance: float) -> bool:
    """Whether :func:`plan` weighs the matrix power for ``system`` (and so reads the caller's history): where it
    does not, a mass-spring system's plan depends only on what :func:`plan`'s memory keys it by."""
    return (not stepwise and not tolerance > 0 and method.linear_map_available and system.linear
            and not system.driven and system.ndof <= LTI_LARGE_MAX_DOFS)


def _plan(dynamics, state, method, step, substeps, stepwise, solver, compiled, tolerance, history) -> Plan:
    if takes_closed_form(dynamics, method, tolerance=tolerance, stepwise=stepwise):
        return Plan(IntervalPath.CLOSED_FORM, step, substeps)
    if dynamics.order == 1:
        linear = None if method.explicit else linear_setup(dynamics, state, solver)
        return Plan(IntervalPath.STEPPING, step, substeps, tolerance, linear)
    system = dynamics.system
    setup = system_setup(system, solver, step=step)
    override = system.definite_jacobian_override
    configuration = dict(
        linear=None if method.explicit else setup,
        definite_jacobian=setup.solve.iterative if override is None else bool(override),
        compiled_assembly=(_compiled_allowed(compiled) and system.compiled_assembly_possible
                           and system.n_springs >= COMPILED_ASSEMBLY_MIN_SPRINGS))
    kernel = _kernel(system, method, setup, compiled)
    if reads_history(system, method, stepwise, tolerance):
        key = interval_key(system, method, setup.policy, step, substeps)
        pays, remember = _lti_power_pays(system, substeps, stepping_compiled=kernel is not None, seen=key in (system.interval_history if history is None else history))
        if pays:
            return Plan(IntervalPath.LTI_POWER, step, substeps, interval_key=key, **configuration)
        return Plan(IntervalPath.STEPPING, step, substeps, kernel=kernel, interval_key=key if remember else None,
                    **configuration)
    return Plan(IntervalPath.STEPPING, step, substeps, tolerance, kernel=kernel, **configuration)


def default_history(dynamics):
    """A mass-spring system's own ``interval_history``; dynamics without one remember nothing."""
    system = getattr(dynamics, "system", None)
    return set() if system is None else system.interval_history


def takes_closed_form(dynamics, method, *, tolerance: float = 0.0, stepwise: bool = False) -> bool:
    """Whether :func:`plan` advances ``dynamics`` in closed form: fixed steps, not ``stepwise``, and
    :func:`closed_form_applies` (the first decision of a plan, also asked alone by the particle's FMU,
    whose closed form is prepared per communication step size)."""
    return not stepwise and not tolerance > 0 and closed_form_applies(dynamics, method)


def closed_form_applies(dynamics, method) -> bool:
    """Whether ``method`` advances ``dynamics`` in closed form: decoupled linear dynamics, a linear one-step map.

    Dynamics stated in decoupled form (no ``system``, such as
    :class:`~integrator.model.particle.ParticleOnLineSecondOrder`) say so
    through ``decoupled_modes()``; a mass-spring system when it is small
    (:data:`CLOSED_FORM_MAX_DOFS`) and its dofs are decoupled.
    """
    if not method.linear_map_available:
        return False
    system = getattr(dynamics, "system", None)
    if system is not None:  # (without building its modes' inputs)
        return system.ndof <= CLOSED_FORM_MAX_DOFS and system.decoupled is not None
    modes = getattr(dynamics, "decoupled_modes", None)  # (optional in the dynamics protocol)
    return modes is not None and modes() is not None


def compiled_available() -> bool:
    """Whether numba is installed (it is a dependency; a stripped environment falls back to numpy)."""
    global _COMPILED_AVAILABLE
    if _COMPILED_AVAILABLE is None:
        _COMPILED_AVAILABLE = importlib.util.find_spec("numba") is not None
    return _COMPILED_AVAILABLE


_COMPILED_AVAILABLE: bool | None = None


def _compiled_allowed(compiled: bool | None) -> bool:
    return compiled is True or (compiled is None and compiled_available())


def _kernel(system, method, setup: LinearSetup, compiled: bool | None) -> Kernel | None:
    """The compiled interval for ``method`` on ``system``, or None (see :func:`plan`).

    Methods that declare a kernel, and matrices the kernels factorize
    themselves (a chain's particle blocks at any length, else dense or
    banded, also where the numpy path would take SuperLU for a band up to
    :data:`COMPILED_BANDED_WIDTH_LIMIT`): wider bands keep SuperLU and CG with
    pyamg's multigrid on the numpy path. A CG policy keeps the numpy path too.
    """
    if not (_compiled_allowed(compiled) and method.compiled) or setup.policy.kind == "cg":
        return None
    if method.explicit:
        return Kernel.EXPLICIT
    solve = setup.solve
    if solve is LinearSolve.CG:
        return Kernel.CG
    if solve in (LinearSolve.DENSE, LinearSolve.BANDED) and system.derived(KernelStructure).block_tridiagonal:
        # a chain, however short: O(n) per factorization instead of the dense LU's O(n^3)
        # (a RODAS4 step of the 20-particle hanging chain: 24 instead of 50 us)
        return Kernel.BLOCK_TRIDIAGONAL
    if solve is LinearSolve.DENSE:
        return Kernel.DENSE
    if solve is LinearSolve.BANDED or (solve is LinearSolve.SPARSE_LU and system.derived(LinearCache).band_layout.width
                                       <= COMPILED_BANDED_WIDTH_LIMIT):
        return Kernel.BANDED
    return None  # wider sparse LU, multigrid-preconditioned CG: from Python


class KernelStructure:
    """What the kernel choice needs of a system's structure (the system's :meth:`derived` data).

    ``block_tridiagonal``: the free-dof matrix couples each of its (at least
    two) particles only with its neighbours in the free numbering, so its
    ``dim x dim`` particle blocks lie on three diagonals (a chain) and the
    kernels' block LU (2x faster than the pointwise band LU on ``chain:200``,
    and than the dense LU on the 20-particle chain) applies.
    """

    def __init__(self, system):
        pattern, dim = system.pattern, system.scene.dim
        rows = np.repeat(np.arange(pattern.n_free), np.diff(pattern.free_indptr))
        # (from two free particles: one particle's block is as fast to solve densely, and the
        # pivoted LU keeps the trapezoidal rule's energy to 1e-11 over 200 steps of h w = 1e4,
        # where the adjugate's inverse lost 1.5e-11)
        self.block_tridiagonal = bool(pattern.n_free > dim and np.all(
            np.abs(rows // dim - pattern.free_indices // dim) <= 1))


def _lti_power_pays(system, substeps: int, *, stepping_compiled: bool, seen: bool) -> tuple[bool, bool]:
    """Whether a linear scene's interval takes the matrix power, and whether the caller is to remember it."""
    if stepping_compiled and substeps < LTI_MIN_SUBSTEPS_COMPILED:
        return False, False
    if system.ndof <= LTI_MAX_DOFS:
        return True, False
    if substeps < LTI_MIN_SUBSTEPS:
        return False, False
    # mid-size: from the second interval with this key, so that a host that
    # varies its step never pays for a power it uses once
    return seen, not seen


def interval_key(system, method, policy, step: float, substeps: int) -> tuple:
    """What decides the powered one-step map of ``system``, as plain data (see :attr:`Plan.interval_key`).

    The method's identity, the policy's kind, the step and the substeps, and
    for a policy that may solve by CG the settings its CG solves get
    (tolerance, iteration cap, preconditioner, fallback): the map is measured
    by stepping, so a CG policy of another tolerance measures another map and
    must not be handed this one. The warm start is left out: it is the
    policy's state, not a setting.
    """
    policy = policy_of(policy)
    return (method.identity, policy.kind, step, substeps, cg_settings(policy, system.pattern.n_free))

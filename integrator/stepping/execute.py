"""Advancing a system over an interval ``H`` with internal step ``h``.

``n = ceil(H / h)`` equal substeps of ``H / n`` are taken. A ratio within
:data:`SUBSTEP_SLACK` of a whole number counts as that number, because
``H / h`` carries round-off: ``1.0 / 0.1`` is ``10.000000000000002``, and a
plain ``ceil`` would take 11 substeps instead of 10. (The slack is absolute,
in substeps: a relative tolerance would swallow whole substeps once the
ratio is large -- ``1 / 1e-9`` would give 999 999 999.) ``h = 0`` or ``h >= H``
means a single step of size ``H``.

Times are computed from integer counters (``t0 + i * H / n``), never by
adding ``h`` repeatedly, so they do not drift over long runs.

How the substeps are taken (all at once in closed form, by a matrix power,
or one by one, compiled or on the numpy path) is decided by
:func:`integrator.stepping.plan.plan`; :func:`execute` carries a plan out, and
:func:`advance` is the two in sequence. With a ``tolerance > 0`` the
substeps are chosen adaptively instead: ``h`` is then the largest step, and
each step is accepted by the method's controller.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

import numpy as np

from ..errors import StepFailure
from ..methods.base import MAX_HALVINGS, free_acceleration
from ..methods.control import Decision, ErrorNorm, StepProposal, STEP_SHRINK_MAX
from ..linalg import factorizations
from ..linalg.factorizations import SolveMemory, StepErrorMemory
from ..linalg.policies import LinearSolve
from ..methods.core import LinearCache, flat
from ..model.builders import max_strain
from ..model.system import at_most
from .closed_form import advance_closed_form, advance_linear_coupled
from .compiled import (CompiledSolveFailure, advance_compiled_adaptive, cg_budget_message, compiled_interval_growth,
                       compiled_observables, keep_fixed_interval, kept_fixed_interval, lightest_solved_mass)
from .guard import check_explicit_interval, checked_correction, checked_step, halving_advice
from .plan import IntervalPath, Kernel, Plan, default_history, plan, reads_history

#: How far above a whole number H / h may be and still count as it, in substeps
#: (far above the division's round-off, ~1e-16 H / h, up to H / h ~ 1e9).
SUBSTEP_SLACK = 1e-6
#: The work one interval may take substep by substep unless the caller allows
#: more (``max_work``); beyond it a tiny ``h`` or a huge interval would keep the
#: caller (an FMU inside a co-simulation) busy for hours. Work is counted, not
#: timed, so the same call is refused on every machine: each substep costs
#: ``unknowns + SUBSTEP_OVERHEAD_UNKNOWNS`` units times the method's ``work_factor``
#: (its solves per step), divided by ``COMPILED_WORK_DISCOUNT`` on a compiled path, and
#: conjugate gradients' iterations are charged by the matrix's nonzeros as they are taken,
#: so that a unit costs about the same time on every path (benchmarks/work_units.py,
#: docs/benchmarks.md "What a unit of work costs"); the default allows about half a minute.
#: The closed-form and matrix-power paths are exempt: their cost does not grow
#: with the substep count.
DEFAULT_MAX_WORK = 1e7
SUBSTEP_OVERHEAD_UNKNOWNS = 30
COMPILED_WORK_DISCOUNT = 50
#: An adaptive trial's price on top of a substep's, as unknowns (discounted on a compiled path like
#: them): its error estimate, norm and controller, which cost about as much as the step itself on a
#: small scene (issue 26: a trial of adaptive implicit Euler on chain:2 took 660 us on the numpy path
#: and 4.3 us compiled, priced at 42 and 0.84 units, 16 and 5 us per unit against the 1-3 elsewhere;
#: ParticleOnLine at tolerance 1e-12 ran 78 s before the limit refused it).
ADAPTIVE_TRIAL_OVERHEAD_UNKNOWNS = 150
#: A conjugate-gradient iteration's price: ``(nonzeros + 6 unknowns) / CG_PRODUCTS_PER_UNIT`` units
#: of the free system (one matrix product and the vector updates; measured 2.2-2.8 ns per nonzero
#: on the compiled path, ``cloth:20`` and ``cloth:40``, so a unit costs the same 2-3 us). CG's
#: iterations are not known before the solve: they are charged as they are taken, against the
#: work the substeps' price leaves (:func:`cg_iteration_budget`), and the interval is refused when
#: they exceed it.
CG_PRODUCTS_PER_UNIT = 1000
#: A numpy multigrid substep's price per nonzero of the free system: pyamg's set-up of every
#: substep and its V-cycles (``cloth:100``, 1.15 million nonzeros: 0.77 s per substep continuing
#: a fall, 4.2 s for the first from rest).
AMG_UNITS_PER_NONZERO = 0.5
#: No budget (paths that take no conjugate-gradient iteration).
UNLIMITED_ITERATIONS = 2**62
#: An adaptive step below this fraction of the interval ends the attempt.
MIN_STEP_FRACTION = 1e-12


def substep_count(H: float, h: float) -> int:
    """Number of equal substeps ``ceil(H / h)`` for an interval ``H`` and maximum step ``h``.

    Raises
    ------
    ValueError
        If ``H`` is not positive and finite or ``h`` is negative or not finite.
    """
    if not (math.isfinite(H) and H > 0):
        raise ValueError(f"the interval `H` must be positive and finite, got {H!r}.")
    if not (math.isfinite(h) and h >= 0):
        raise ValueError(f"the step `h` must be non-negative and finite (0 for one step), got {h!r}.")
    if h == 0 or h >= H:
        return 1
    ratio = H / h
    if not math.isfinite(ratio):
        raise StepFailure(f"the interval {H!r} s with the step h = {h!r} s needs more substeps than can be counted "
                          "(H / h overflows); raise `h`")
    slack = max(SUBSTEP_SLACK, 4e-16 * ratio)  # the division's round-off for huge ratios
    return max(1, math.ceil(ratio - slack))


#: What a linear solve that did not converge by CG and was finished by SuperLU reports.
FELL_BACK_SUFFIX = "_then_sparse_lu"


def _reported_paths():
    """Every value :func:`solver_path` can give, in the order the FMU's description lists them: derived from
    the plan's vocabulary, so that a new interval path, linear solve or kernel is reported without a second list."""
    direct = [solve.value for solve in LinearSolve if not solve.iterative]
    iterative = [solve.value for solve in LinearSolve if solve.iterative]
    values = ([path.value for path in IntervalPath if path is not IntervalPath.STEPPING]
              + ["explicit",          # no linear solve (explicit methods)
                 "at_rest"]           # the right-hand side was exactly zero (at rest in equilibrium): nothing solved
              + direct + ["factorized_once"]  # a linear scene's constant matrix, factorized once per step size
              + iterative + [value + FELL_BACK_SUFFIX for value in iterative]
              + [kernel.value for kernel in Kernel])
    return [(value.upper(), value) for value in values]


class _Reported(str, enum.Enum):
    """A reported name: prints as its value."""

    def __str__(self) -> str:
        return self.value

    __format__ = str.__format__


#: What ``solver_path`` reports: how an interval was advanced or how its linear systems were solved.
SolvePath = _Reported("SolvePath", _reported_paths(), module=__name__)




#: The reported value of each plan vocabulary word, as a plain string looked up rather than built
#: per interval (an enum's ``.value`` or lookup by value costs a sizeable part of a small interval).
_INTERVAL_REPORTS = {path: SolvePath(path.value).value for path in IntervalPath if path is not IntervalPath.STEPPING}
_KERNEL_REPORTS = {kernel: SolvePath(kernel.value).value for kernel in Kernel}
_SOLVE_REPORTS = {solve: SolvePath(solve.value).value for solve in LinearSolve}
_FELL_BACK_REPORTS = {solve: SolvePath(solve.value + FELL_BACK_SUFFIX).value for solve in LinearSolve if solve.iterative}
_AT_REST, _EXPLICIT, _FACTORIZED_ONCE = SolvePath.AT_REST.value, SolvePath.EXPLICIT.value, SolvePath.FACTORIZED_ONCE.value


def solver_path(plan: Plan, *, at_rest: bool = False, fell_back: bool = False) -> SolvePath:
    """What ``solver_path`` reports for an interval executed by ``plan`` whose last solve met ``at_rest``/``fell_back``."""
    return SolvePath(reported_value(plan, at_rest=at_rest, fell_back=fell_back))


def reported_value(plan: Plan, *, at_rest: bool = False, fell_back: bool = False) -> str:
    """:func:`solver_path`'s value, the string an :class:`AdvanceResult` carries."""
    if plan.interval is not IntervalPath.STEPPING:
        return _INTERVAL_REPORTS[plan.interval]
    if plan.kernel is not None:
        return _AT_REST if at_rest and plan.kernel is not Kernel.EXPLICIT else _KERNEL_REPORTS[plan.kernel]
    if plan.linear is None:
        return _EXPLICIT
    if at_rest:
        return _AT_REST
    if plan.linear.factorized_once:
        return _FACTORIZED_ONCE
    if fell_back:
        return _FELL_BACK_REPORTS[plan.linear.solve]
    return _SOLVE_REPORTS[plan.linear.solve]


class AdvanceResult(NamedTuple):
    """A state after an interval, with the work it took, the plan that ran and what it met.

    ``path``: what ``solver_path`` reports (a :class:`SolvePath` value, from
    the plan and the outcome, :func:`solver_path`). ``plan``: the plan
    executed (the numpy path's when the kernels' CG gave up:
    ``compiled_failed``). ``rejected_steps``: adaptive steps tried and
    rejected, or fixed steps a method redid in pieces. ``proposal``: what the
    adaptive controller proposes for the next interval (its step, order and
    memory); pass it back as ``proposal=`` to continue seamlessly.
    ``at_rest``, ``fell_back``: what the last linear solve met (nothing to
    solve; CG not converging, SuperLU finishing). ``solve_memory``: CG's last
    solutions where the interval's solves are only as exact as the step (fixed
    implicit Euler steps solved by CG under the default policy), else None;
    pass it back as ``solve_memory=`` to continue seamlessly.
    """

    state: object
    substeps: int
    linear_iterations: int
    newton_iterations: int
    path: str
    plan: Plan
    rejected_steps: int = 0
    proposal: StepProposal = StepProposal()
    at_rest: bool = False
    fell_back: bool = False
    compiled_failed: bool = False
    solve_memory: SolveMemory | None = None


#: A fixed-step interval's proposal: no controller memory.
_NO_PROPOSAL = StepProposal()


def _result(plan: Plan, state, substeps: int, linear_iterations: int = 0, newton_iterations: int = 0, *,
            rejected: int = 0, proposal: StepProposal = _NO_PROPOSAL, at_rest: bool = False,
            fell_back: bool = False, solve_memory: SolveMemory | None = None) -> AdvanceResult:
    path = reported_value(plan, at_rest=at_rest, fell_back=fell_back)
    return AdvanceResult(state, substeps, linear_iterations, newton_iterations, path, plan, rejected, proposal,
                         at_rest, fell_back, False, solve_memory)


def unknowns(state) -> int:
    """Positions and velocities (second order) or components (first order) of ``state``."""
    return int(state.size) if isinstance(state, np.ndarray) else 2 * int(state.x.size)


def work_per_substep(state, compiled: bool, *, method=None, multigrid_nonzeros: int = 0,
                     adaptive: bool = False) -> float:
    """Work units of one substep on ``state`` (see :data:`DEFAULT_MAX_WORK`), or of an ``adaptive`` trial.

    ``method``'s :attr:`~integrator.methods.base.Method.work_factor` scales it (a step of RODAS4
    solves six stages; an adaptive trial its ``adaptive_work_factor``); ``multigrid_nonzeros``: the
    free system's nonzeros where the numpy CG is preconditioned by multigrid, whose set-up each
    substep pays (:data:`AMG_UNITS_PER_NONZERO`). An adaptive trial adds
    :data:`ADAPTIVE_TRIAL_OVERHEAD_UNKNOWNS`.
    """
    factor = 1.0 if method is None else method.adaptive_work_factor if adaptive else method.work_factor
    units = (unknowns(state) + SUBSTEP_OVERHEAD_UNKNOWNS) * factor
    if compiled:
        units /= COMPILED_WORK_DISCOUNT
    else:
        units += AMG_UNITS_PER_NONZERO * multigrid_nonzeros * factor
    if adaptive:
        units += ADAPTIVE_TRIAL_OVERHEAD_UNKNOWNS / (COMPILED_WORK_DISCOUNT if compiled else 1)
    return float(units)


def cg_iteration_units(system) -> float:
    """The price of one conjugate-gradient iteration on ``system``'s free matrix (:data:`CG_PRODUCTS_PER_UNIT`)."""
    return (system.pattern.free_indices.size + 6 * system.free_dofs.size) / CG_PRODUCTS_PER_UNIT


def _numpy_cg(plan: Plan) -> bool:
    """Whether ``plan``'s substeps solve by conjugate gradients on the numpy path."""
    return plan.kernel is None and plan.linear is not None and plan.linear.solve.iterative


def uses_cg(plan: Plan) -> bool:
    """Whether ``plan``'s substeps solve by conjugate gradients (compiled or numpy)."""
    return plan.kernel is Kernel.CG or _numpy_cg(plan)


def cg_iteration_budget(plan: Plan, dynamics, left: float) -> int:
    """The conjugate-gradient iterations the work ``left`` by the substeps' price pays for (on paths without CG:
    :data:`UNLIMITED_ITERATIONS`)."""
    system = getattr(dynamics, "system", None)
    if system is None or not uses_cg(plan):
        return UNLIMITED_ITERATIONS
    return bounded_count(max(0.0, left) / cg_iteration_units(system))


def bounded_count(value: float) -> int:
    """``int(value)``, at most :data:`UNLIMITED_ITERATIONS`: a count the kernels take as an int64 (a ``max_work``
    of 1e300, or inf, allows that many iterations or trials, and no more can be taken anyway)."""
    return UNLIMITED_ITERATIONS if not value < UNLIMITED_ITERATIONS else int(value)


def substep_price(plan: Plan, dynamics, state, method) -> float:
    """The work units of one of ``plan``'s substeps (or adaptive trials), before any CG iteration."""
    return work_per_substep(state, plan.compiled, method=method, multigrid_nonzeros=multigrid_nonzeros(plan, dynamics),
                            adaptive=plan.adaptive)


def substeps_price(plan: Plan, dynamics, state, method) -> float:
    """The work units of ``plan``'s fixed substeps, checked against ``max_work`` before the first (CG's
    iterations come on top, as they are taken)."""
    return plan.substeps * substep_price(plan, dynamics, state, method)


def charged_work(plan: Plan, dynamics, state, method, linear_iterations: int, trials: int = 0) -> float:
    """The work units an executed interval of ``plan`` was charged against ``max_work``: its substeps' price
    (an adaptive one's: its ``trials``, accepted and rejected) and its conjugate-gradient iterations' (what
    benchmarks/work_units.py times)."""
    work = trials * substep_price(plan, dynamics, state, method) if plan.adaptive else substeps_price(
        plan, dynamics, state, method)
    if uses_cg(plan):
        work += linear_iterations * cg_iteration_units(dynamics.system)
    return work


def multigrid_nonzeros(plan: Plan, dynamics) -> int:
    """The free system's nonzeros where ``plan``'s numpy CG is preconditioned by multigrid, else 0."""
    system = getattr(dynamics, "system", None)
    if system is None or not _numpy_cg(plan) or plan.linear.solve is not LinearSolve.CG_AMG:
        return 0
    return int(system.pattern.free_indices.size)


def check_max_work(max_work) -> float:
    if not (isinstance(max_work, (int, float)) and max_work > 0 and not math.isnan(max_work)):
        raise ValueError(f"`max_work` must be a positive number (work units, see DEFAULT_MAX_WORK), got {max_work!r}.")
    return float(max_work)


def observables(system, state, plan: Plan | None = None) -> tuple[float, float, float]:
    """``(kinetic, potential, max_strain)`` of a mass-spring ``state``: what an FMU publishes after a step.

    By the kernels where ``plan`` (the one that made ``state``) ran compiled, its arrays then
    built; else :meth:`~integrator.model.system.MassSpringSystem.energy` and
    :func:`~integrator.model.builders.max_strain`, which the kernels are tested equal to.
    """
    if plan is not None and plan.compiled:
        return compiled_observables(plan, system, state)
    kinetic, potential = system.energy(state)
    return kinetic, potential, max_strain(system.scene, state.x.reshape(-1, system.scene.dim))


def advance(dynamics, state, method, H: float, h: float, *, solver=None, stepwise: bool = False,
            tolerance: float = 0.0, proposal: StepProposal | None = None, compiled: bool | None = None,
            max_work: float = DEFAULT_MAX_WORK, history=None, solve_memory: SolveMemory | None = None) -> AdvanceResult:
    """Advance ``state`` of ``dynamics`` over ``H`` with substeps of at most ``h``: :func:`plan`, then :func:`execute`.

    Parameters
    ----------
    dynamics : first- or second-order dynamics (input held fixed)
    state : ndarray, shape (n,) for first order, or SecondOrderState
    method : Method
    H, h : float
        Interval and maximum internal step, s.
    solver : linear-solver policy (:mod:`integrator.linalg.policies`), default auto
    stepwise : bool
        Take the substeps one by one even where the plan has a closed form
        or a matrix power (they agree up to round-off; for tests and benchmarks).
    tolerance : float
        0: ``ceil(H / h)`` equal substeps. Above 0: adaptive substeps of at
        most ``h`` (0: ``H``), chosen by the method's controller; only for
        adaptive methods.
    proposal : StepProposal
        Adaptive stepping: where the previous interval's controller left off.
    solve_memory : SolveMemory, optional
        CG's last solutions from the previous interval (its result's
        ``solve_memory``), where ``state`` is that interval's end: the first
        solves start from them and are only as exact as the step (without,
        they solve to CG's ``rtol`` from a cold start).
    compiled : bool or None
        ``False``: step in Python (the numpy reference of the kernels);
        ``None``: the compiled interval where the plan has one.
    max_work : float
        The most work (:data:`DEFAULT_MAX_WORK`) the interval may take substep
        by substep; a larger need is refused before any substep is taken.
    history : set, optional
        The caller's memory of the intervals stepped before (plain keys, see
        :attr:`~integrator.stepping.plan.Plan.remembers`); default: the
        mass-spring system's own ``interval_history``.

    Raises
    ------
    StepFailure
        If a substep fails (linear or Newton solve) or produces a non-finite
        state, or the interval needs more than ``max_work``. ``state`` itself is
        untouched, so the caller keeps the last good state.
    """
    chosen = plan_interval(dynamics, state, method, H, h, tolerance=tolerance, stepwise=stepwise, solver=solver,
                           compiled=compiled, history=history)
    return execute(chosen, dynamics, state, method, H, proposal=proposal, max_work=max_work, history=history,
                   solve_memory=solve_memory)


class Advancer:
    """A mass-spring system advanced with one method and one set of settings, interval after interval: what a
    co-simulation's communication steps call.

    :func:`advance` binds the input, plans and dispatches anew at every call: some 10 us of
    Python on a 200-particle chain (a quarter of a compiled substep), about twice that
    where it runs after a kernel that evicted the interpreter's caches. Where the plan of
    an interval length is a compiled fixed interval that reads neither the state nor the
    caller's history (:func:`~integrator.stepping.plan.reads_history`; :func:`plan` then
    keeps it, so it is the same plan every call), the compiled call :func:`execute` made
    for it is kept here per length and called directly, with :func:`execute`'s checks
    and result; anything else goes through :func:`plan_interval` and :func:`execute`.
    Calls give the same results as :func:`advance` with these settings, bit for bit.

    Parameters
    ----------
    system : MassSpringSystem
    method : Method
    h : float
        The largest substep, s (as :func:`advance`'s ``h``).
    tolerance, solver, max_work
        As :func:`advance`'s; the history is the system's own ``interval_history``.
    """

    #: Interval lengths kept before all are forgotten (a host varying its step keeps one per length)
    MAX_KEPT = 256

    def __init__(self, system, method, h: float, *, tolerance: float = 0.0, solver=None,
                 max_work: float = DEFAULT_MAX_WORK):
        self.system, self.method, self.h, self.tolerance, self.solver = system, method, h, tolerance, solver
        self.max_work = max_work if max_work is DEFAULT_MAX_WORK else check_max_work(max_work)
        self._kept: dict[float, tuple] = {}  # interval length -> (plan, CompiledFixedInterval, reports by at_rest)
        self._keeps = method.compiled and not tolerance > 0 and not reads_history(system, method, False, tolerance)

    def __call__(self, state, drag, H: float, proposal: StepProposal | None = None,
                 solve_memory: SolveMemory | None = None) -> AdvanceResult:
        """``state`` advanced over ``H`` under ``drag`` (one force per loaded particle, or None), as
        :func:`advance` would with ``proposal`` and ``solve_memory``. Raises :class:`StepFailure` as it does,
        ``state`` untouched."""
        kept = self._kept.get(H)
        if kept is None:
            return self._planned(state, drag, H, proposal, solve_memory)
        chosen, interval, paths = kept
        drag = self.system.checked_drag(drag)
        try:
            new_state, rejected, at_rest, iterations, memory = interval(state, drag, solve_memory)
        except CompiledSolveFailure:  # (as execute: the same plan again on the numpy path)
            return execute(chosen.on_numpy(), self.system.bind(drag), state, self.method, H, proposal=proposal,
                           max_work=self.max_work, history=self.system.interval_history,
                           solve_memory=solve_memory)._replace(compiled_failed=True)
        if self.method.explicit:
            growth = compiled_interval_growth(chosen, self.system, drag, state, new_state, H)
            check_explicit_interval(self.method, *growth, H, chosen.step, driven=self.system.driven)
        # (execute's _result with the plan's two reports worked out when it was kept)
        return AdvanceResult(new_state, chosen.substeps, iterations, 0, paths[at_rest], chosen, rejected,
                             _NO_PROPOSAL, at_rest, False, False, memory)

    def _planned(self, state, drag, H: float, proposal, solve_memory) -> AdvanceResult:
        dynamics = self.system.bind(drag)
        history = self.system.interval_history
        chosen = plan_interval(dynamics, state, self.method, H, self.h, tolerance=self.tolerance,
                               solver=self.solver, history=history)
        result = execute(chosen, dynamics, state, self.method, H, proposal=proposal, max_work=self.max_work,
                         history=history, solve_memory=solve_memory)
        if self._keeps and chosen.compiled and chosen.interval is IntervalPath.STEPPING and not result.compiled_failed:
            interval = kept_fixed_interval(chosen, self.system, self.method, self.max_work)
            if interval is not None:
                if len(self._kept) >= self.MAX_KEPT:
                    self._kept.clear()
                self._kept[H] = (chosen, interval, {rest: reported_value(chosen, at_rest=rest) for rest in (False, True)})
        return result


def plan_interval(dynamics, state, method, H: float, h: float, *, tolerance: float = 0.0, stepwise: bool = False,
                  solver=None, compiled: bool | None = None, history=()) -> Plan:
    """The :func:`plan` of the interval ``H`` with substeps of at most ``h`` (``ceil(H / h)`` equal ones, or
    adaptive ones of at most ``h`` with ``tolerance > 0``): what :func:`advance` executes."""
    if tolerance != 0.0:
        if not (math.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"the `tolerance` must be non-negative and finite (0 for fixed steps), got {tolerance!r}.")
        step, substeps = (H if h == 0 else min(h, H)), 0
    else:
        substeps = substep_count(H, h)
        step = H / substeps
    return plan(dynamics, state, method, step=step, substeps=substeps, stepwise=stepwise, solver=solver,
                compiled=compiled, tolerance=tolerance, history=history)


def execute(plan: Plan, dynamics, state, method, H: float, *, proposal: StepProposal | None = None,
            max_work: float = DEFAULT_MAX_WORK, history=None, solve_memory: SolveMemory | None = None) -> AdvanceResult:
    """Carry out ``plan`` over the interval ``H`` from ``state``: the one function that executes a plan.

    A compiled interval whose CG gives up (an indefinite matrix) is executed
    again, the same plan on the numpy path with every argument, whose CG
    falls back to SuperLU. After success, a key the plan :attr:`remembers`
    goes into ``history``. Raises :class:`StepFailure` as :func:`advance`.
    """
    if max_work is not DEFAULT_MAX_WORK:
        max_work = check_max_work(max_work)
    check_masses_carried(plan, dynamics, state, method, H, max_work)
    try:
        result = _execute(plan, _configured(plan, dynamics), state, method, H, proposal, max_work, solve_memory)
    except CompiledSolveFailure:
        on_numpy = plan.on_numpy()
        result = _execute(on_numpy, _configured(on_numpy, dynamics), state, method, H, proposal, max_work,
                          solve_memory)._replace(compiled_failed=True)
    if method.explicit and plan.interval is IntervalPath.STEPPING and dynamics.order == 2:
        growth = (compiled_interval_growth(result.plan, dynamics.system, dynamics.drag, state, result.state, H)
                  if result.plan.compiled else dynamics.interval_growth(state, result.state, H))
        check_explicit_interval(method, *growth, H, plan.step, driven=dynamics.system.driven)
    if plan.interval_key is not None and plan.remembers is not None:  # (the first test is the cheap one)
        (default_history(dynamics) if history is None else history).add(plan.remembers)
    return result


def check_masses_carried(plan: Plan, dynamics, state, method, H: float, max_work: float) -> None:
    """Refuse (:class:`StepFailure`) an interval of a linearized implicit method whose steps a cluster of the
    scene's springs outweighs the masses it moves at
    (:meth:`~integrator.model.system.MassSpringSystem.stiff_cluster`), before any substep is taken.

    Such a step is not wrong by its own checks: its solve loses the cluster's masses in round-off and
    returns the motion they carry wrong, with OK (a dumbbell of 1e21 N/m hung on a spring of 0 fell 3% off
    in 0.2 s at h = 1e-3, of 1e24 N/m 2-46% by method; from about 1e28 N/m the matrix is singular at any
    piece, and "reduce `h`" was the only advice). The refusal names the spring and says whether a shorter
    step would carry it within ``max_work`` or whether no step the work limit pays for can. The Newton
    methods correct their solves against the residual and are not refused here (their failures get the
    same note, :func:`~.guard.halving_advice`); a closed form has no springs.
    """
    if not method.linearized or method.explicit or plan.interval is IntervalPath.CLOSED_FORM:
        return
    system = getattr(dynamics, "system", None)
    cluster = None if system is None or dynamics.order != 2 else system.stiff_cluster(plan.step)
    if cluster is None:
        return
    needed = at_most(cluster.needed_step)
    with np.errstate(over="ignore", divide="ignore"):
        substeps = math.ceil(H / needed) if needed > 0 and math.isfinite(H / needed) else math.inf
    work = substeps * substep_price(plan, dynamics, state, method)
    if work <= max_work:
        remedy = (f"reduce `h` to {needed:g} s or less ({substeps} substeps in this step of {H:g} s), or make it "
                  f"softer ({cluster.softer()})")
    else:
        remedy = (f"make it softer ({cluster.softer()}) or a rigid link of a coarser scene: steps short enough for it "
                  f"({needed:g} s or less) would take {float(substeps):.3g} substeps in this step of {H:g} s, more "
                  f"work than `max_work` = {max_work:.3g} allows")
    raise StepFailure(f"{cluster.description()}; {remedy}")


def _configured(plan: Plan, dynamics):
    """``dynamics`` with the force evaluation ``plan`` chose, where Python evaluates forces (the
    kernels take theirs from the scene arrays; the closed form evaluates none)."""
    if plan.kernel is not None or plan.interval is IntervalPath.CLOSED_FORM or dynamics.order != 2:
        return dynamics
    return dynamics.configured(definite_jacobian=plan.definite_jacobian, compiled_assembly=plan.compiled_assembly)


def _execute(plan: Plan, dynamics, state, method, H, proposal, max_work, solve_memory) -> AdvanceResult:
    if plan.interval is IntervalPath.CLOSED_FORM or plan.interval is IntervalPath.LTI_POWER:
        dt, n = plan.step, plan.substeps
        # (the closed form runs on Python floats, the matrix power silences its own overflow)
        if plan.interval is IntervalPath.CLOSED_FORM:
            jumped = advance_closed_form(dynamics, state, method, dt, n)
        else:
            jumped = advance_linear_coupled(dynamics, state, method, plan)
        if jumped is False:
            raise StepFailure(f"{method.name} produced a non-finite state, or one whose energy overflows double "
                              f"precision, within {n} substeps of {dt:g} s: the loads or the state are too large for "
                              "the scene")
        return _result(plan, jumped, n)
    if plan.adaptive:
        return _adaptive(plan, dynamics, state, method, H, proposal, max_work)
    return _fixed(plan, dynamics, state, method, H, max_work, solve_memory)


def _fixed(plan: Plan, dynamics, state, method, H, max_work, solve_memory) -> AdvanceResult:
    """``plan.substeps`` equal substeps: in one compiled call, or one by one on the numpy path."""
    dt, n = plan.step, plan.substeps
    if plan.compiled:  # (every communication step of a co-simulation: the price is worked out once)
        interval = kept_fixed_interval(plan, dynamics.system, method, max_work)
        if interval is None:
            interval = keep_fixed_interval(plan, dynamics.system, method, max_work,
                                              *_priced(plan, dynamics, state, method, max_work))
        work, budget = interval.work, interval.cg_budget
    else:
        interval, (work, budget) = None, _priced(plan, dynamics, state, method, max_work)
    if work > max_work:
        raise StepFailure(
            f"the interval {H:g} s needs {n} substeps of {dt:g} s, each of {unknowns(state)} unknowns on the "
            f"{reported_value(plan)} path, work {work:.3g}, more than `max_work` = {max_work:.3g} (about 1-5 us per unit); "
            "raise `h`, shorten the communication step, or raise `max_work`"
        )
    if interval is not None:
        new_state, rejected, at_rest, iterations, memory = interval(state, dynamics.drag, solve_memory)
        return _result(plan, new_state, n, iterations, rejected=rejected, at_rest=at_rest, solve_memory=memory)
    counts = _Counts(budget=max_work - work, per_piece=work / n, cg_budget=budget)
    current, memory = state, None  # memory: a multistep method's history within this interval
    cache = _step_error_cache(plan, dynamics, method, solve_memory)
    counts.step_memory = None if cache is None else cache.step_memory
    try:
        for substep in range(n):
            try:
                current, memory = _substep(plan, dynamics, method, current, dt, memory, counts, 0)
            except StepFailure as failure:
                raise StepFailure(f"substep {substep + 1} of {n}: {failure.message}",
                                  linear_iterations=counts.linear_iterations,
                                  newton_iterations=counts.newton_iterations) from None
        kept = None if cache is None else cache.step_memory.kept()
    finally:
        if cache is not None:
            cache.step_memory = None
    return _result(plan, current, n, counts.linear_iterations, counts.newton_iterations, rejected=counts.rejected,
                   at_rest=counts.at_rest, fell_back=counts.fell_back, solve_memory=kept)


def _step_error_cache(plan: Plan, dynamics, method, start: SolveMemory | None = None):
    """Where an interval of fixed implicit Euler steps solved by CG keeps its :class:`StepErrorMemory` (set
    here from the caller's ``start``, for the interval only), or None for any other interval: the numpy twin of
    the compiled CG's rule."""
    system = getattr(dynamics, "system", None)
    lightest = lightest_solved_mass(plan, system, method) if system is not None and plan.linear is not None and (
        plan.linear.solve.iterative) else 0.0
    if not lightest * factorizations.CG_LOCAL_ERROR_FRACTION > 0:  # (as the kernels: no rule, no memory)
        return None
    cache = system.derived(LinearCache)
    start = None if start is None else start.checked(system.free_dofs.size)
    cache.step_memory = StepErrorMemory(0.5 * factorizations.CG_LOCAL_ERROR_FRACTION * lightest, start)
    return cache


def _priced(plan: Plan, dynamics, state, method, max_work: float) -> tuple[float, int]:
    """``(work units, CG iterations left)`` of ``plan``'s fixed substeps under ``max_work``."""
    price = substeps_price(plan, dynamics, state, method)
    return price, cg_iteration_budget(plan, dynamics, max_work - price)


class _Counts:
    """What the substeps of a fixed interval did, and the work left for the pieces of split ones."""

    def __init__(self, *, budget: float, per_piece: float, cg_budget: int = UNLIMITED_ITERATIONS):
        self.linear_iterations = self.newton_iterations = self.rejected = 0
        self.at_rest = self.fell_back = False
        self.budget, self.per_piece, self.cg_budget = budget, per_piece, cg_budget
        #: CG's memory of the last solutions while an interval of implicit Euler solves by CG (else None)
        self.step_memory = None

    def check_cg_budget(self, dt: float) -> None:
        """Refuse the interval once its CG iterations pass what ``max_work`` left them: checked after every
        piece, since a substep redone in halves down to 2**MAX_HALVINGS pieces could otherwise take
        thousands of capped solves before its end (a random spring graph's step ran for hours, issue 26)."""
        if self.linear_iterations > self.cg_budget:
            raise StepFailure(cg_budget_message(f"a piece of {dt:g} s", self.linear_iterations, self.cg_budget),
                              linear_iterations=self.linear_iterations)

    def add(self, stats) -> None:
        self.linear_iterations += stats.linear_iterations
        self.newton_iterations += stats.newton_iterations
        self.rejected += stats.rejected
        self.at_rest, self.fell_back = stats.at_rest, stats.fell_back


def _substep(plan: Plan, dynamics, method, state, dt: float, memory, counts: _Counts, depth: int):
    """One substep, checked (:func:`checked_step`); an implicit method's failed one is redone as two halves.

    Depth first, at most :data:`MAX_HALVINGS` deep, each piece paid from the
    interval's work budget; a multistep method restarts after a split (its
    history has another spacing). An explicit method is not split: past its
    stability bound its step is refused, the lesson it is here to show.
    Returns ``(state, memory)``. A failed piece leaves CG's memory of the last solutions as it was (it
    measures implicit Euler's error by the steps taken: :class:`~integrator.linalg.factorizations.StepErrorMemory`).
    """
    step_memory = counts.step_memory
    remembered = None if step_memory is None else list(step_memory.solutions)
    try:
        result = checked_step(dynamics, method, state, dt, memory, plan.linear)
    except StepFailure as failure:
        if step_memory is not None:
            step_memory.solutions = remembered
        counts.linear_iterations += failure.linear_iterations
        counts.newton_iterations += failure.newton_iterations
        counts.check_cg_budget(dt)
        corrected = _corrected(plan, dynamics, method, state, dt, failure, counts)
        if corrected is not None:
            return corrected, None
        if method.explicit:
            raise
        if depth >= MAX_HALVINGS:
            advice = halving_advice(dynamics, state, dt, not_physical=failure.not_physical)
            advice = "" if advice is None else f"; {advice}"
            raise StepFailure(f"{failure.message} (even in {2 ** depth} pieces of {dt:g} s){advice}") from None
        if counts.budget < 2 * counts.per_piece:
            raise StepFailure(f"{failure.message}; splitting the step would take more work than `max_work` "
                              "allows") from None
        counts.budget -= 2 * counts.per_piece
        counts.rejected += 1
        half, _ = _substep(plan, dynamics, method, state, 0.5 * dt, None, counts, depth + 1)
        return _substep(plan, dynamics, method, half, 0.5 * dt, None, counts, depth + 1)[0], None
    counts.add(result.stats)
    counts.check_cg_budget(dt)
    return result.state, result.memory


def _corrected(plan: Plan, dynamics, method, state, dt: float, failure: StepFailure, counts: _Counts):
    """The guard's refused step corrected (:func:`~.guard.checked_correction`), counted as a step redone; None
    where the method does not correct, the work left does not pay for it, or the correction is refused too.

    The interval's CG memory then holds the corrected step's velocity change, as if the step had been
    solved so (the correction's own solve neither reads nor changes it).
    """
    if not (method.corrects_refused_steps and failure.not_physical and failure.refused is not None
            and dynamics.order == 2 and counts.budget >= counts.per_piece):
        return None
    counts.budget -= counts.per_piece
    try:
        corrected, stats = checked_correction(dynamics, method, state, failure.refused, dt, plan.linear)
    except StepFailure as refusal:
        counts.linear_iterations += refusal.linear_iterations
        counts.check_cg_budget(dt)
        return None
    counts.add(stats)
    counts.rejected += 1
    counts.check_cg_budget(dt)
    if counts.step_memory is not None:
        counts.step_memory.remember(dt, (corrected.v - state.v)[dynamics.free_dofs])
    return corrected


def _adaptive(plan: Plan, dynamics, state, method, H, proposal, max_work) -> AdvanceResult:
    """Steps of at most ``plan.step`` over ``H`` chosen by the method's controller.

    Each step's embedded estimate is measured by :class:`~integrator.methods.control.ErrorNorm`
    (absolute and relative tolerance both ``plan.tolerance``, on every
    position and velocity); the controller (:attr:`Method.controller`: PI
    control with the method's error order, or the extrapolation's
    order-and-step control) accepts or rejects it and proposes the next step.
    A step whose solve fails or whose result is not finite is rejected. The
    last step is shortened to end exactly at ``H``; ``proposal`` starts where
    the previous interval's controller left off (without one, the first step
    is :func:`initial_step`), and the result's is what it proposes next. A
    compiled plan runs the whole interval in one kernel call, decision for
    decision the same.

    Raises :class:`StepFailure` when the method has no error estimate, when
    the step falls below ``1e-12 H``, or after more trials than ``max_work``
    allows (each trial costs one substep's work, :func:`work_per_substep`).
    """
    tolerance, h_max = plan.tolerance, plan.step
    if not method.adaptive:
        raise StepFailure(f"method {method.name!r} has no error estimate, so it cannot step adaptively "
                          f"(tolerance {tolerance:g}); use tolerance = 0 or an adaptive method")
    controller = method.controller
    error_norm = ErrorNorm(tolerance)
    previous = proposal if proposal is not None else StepProposal()
    dt = min(previous.step, h_max) if previous.step > 0 else initial_step(dynamics, state, h_max)
    trial_work = substep_price(plan, dynamics, state, method)
    max_trials = max(1, bounded_count(max_work / trial_work))
    # (steps are at most h_max: an interval that needs more of them than the work allows is refused now,
    # not after every trial it can pay for)
    at_least = H / h_max * (1.0 - 1e-12)
    if not at_least <= max_trials:  # (also where H / h overflows, as for h = 5e-324)
        fewest = f"{math.ceil(at_least)}" if math.isfinite(at_least) else "more than can be counted"
        raise StepFailure(f"adaptive {method.name}: the interval {H:g} s needs at least {fewest} steps of at most "
                          f"h = {h_max:g} s, more than the {max_trials} that `max_work` = {max_work:.3g} allows; "
                          "raise `h`, shorten the communication step, or raise `max_work`")
    fewest = math.ceil(at_least)
    # CG's iterations from what the fewest trials leave (the trials themselves stop at max_trials)
    budget = cg_iteration_budget(plan, dynamics, max_work - fewest * trial_work)
    if plan.compiled:
        new_state, accepted, rejected, next_proposal, iterations = advance_compiled_adaptive(
            plan, dynamics, state, method, H, dt, previous, min_step_fraction=MIN_STEP_FRACTION,
            max_trials=max_trials, cg_budget=budget)
        return _result(plan, new_state, accepted, iterations, rejected=rejected, proposal=next_proposal)
    elapsed = 0.0
    accepted = rejected = linear_iterations = 0
    after_rejection = at_rest = fell_back = False
    current = state

    def too_small(step: float) -> StepFailure:
        return StepFailure(
            f"adaptive {method.name}: the step fell to {step:g} s after {accepted} accepted and {rejected} "
            f"rejected steps, {elapsed:g} s into the interval of {H:g} s; the tolerance {tolerance:g} cannot be met",
            linear_iterations=linear_iterations)

    while elapsed < H:
        remaining = H - elapsed
        last = dt >= remaining * (1.0 - 1e-12)
        trial = remaining if last else dt
        if not trial > 0:  # (a proposal that underflowed to 0 s, at steps of denormal length)
            raise too_small(trial)
        try:
            result = checked_step(dynamics, method, current, trial, previous.order or None, plan.linear, error_norm)
            linear_iterations += result.stats.linear_iterations
            decision = controller.decide(trial, result, previous, after_rejection)
        except StepFailure as failure:
            linear_iterations += failure.linear_iterations
            decision = Decision(False, previous._replace(step=trial * STEP_SHRINK_MAX))
        if decision.accept:
            current, at_rest, fell_back = result.state, result.stats.at_rest, result.stats.fell_back
            elapsed = H if last else elapsed + trial
            accepted += 1
            # a last step shortened to end at H says nothing about the step the
            # controller would take: grow from the step it had planned
            growth = decision.proposal.step / trial
            step = min(h_max, max(trial, dt if last else 0.0) * growth)
            previous = decision.proposal._replace(step=step)
            dt, after_rejection = step, False
        else:
            rejected += 1
            dt = decision.proposal.step
            previous = decision.proposal._replace(step=dt)
            after_rejection = True
            if dt < MIN_STEP_FRACTION * H:
                raise too_small(dt)
        if linear_iterations > budget:
            raise StepFailure(cg_budget_message(f"adaptive {method.name}, {accepted + rejected} trial steps",
                                                linear_iterations, budget), linear_iterations=linear_iterations)
        if accepted + rejected > max_trials:
            raise StepFailure(f"adaptive {method.name}: more than {max_trials} steps in one interval of {H:g} s at "
                              f"tolerance {tolerance:g} (the work `max_work` = {max_work:.3g} allows); loosen the "
                              "tolerance, shorten the communication step, or raise `max_work`",
                              linear_iterations=linear_iterations)
    return _result(plan, current, accepted, linear_iterations, rejected=rejected, proposal=previous, at_rest=at_rest,
                   fell_back=fell_back)


#: The first adaptive step, without a proposal, changes no component by more
#: than this fraction of its scale ``1 + |y|`` at the initial rate (as Hairer,
#: Norsett and Wanner I, II.4: ``0.01 ||y|| / ||f||``).
INITIAL_STEP_FRACTION = 0.01


def initial_step(dynamics, state, h_max: float) -> float:
    """The first adaptive step: ``0.01 / max_i (|f_i| / (1 + |y_i|))`` at the initial state, at most ``h_max``.

    Starting with the largest step instead lets a method accept a first step
    whose estimate is not yet in its asymptotic range (the extrapolated Euler
    on ``x' = -5 x`` over one second took a step of ``h k = 5`` and ended with
    6x the tolerance). The controller grows the step by up to 5x per step.
    """
    y0 = flat(state)
    if dynamics.order == 1:
        rate = dynamics.rhs(state)
    else:
        rate = np.concatenate([state.v, free_acceleration(dynamics, dynamics.forces(state.x, state.v))])
    with np.errstate(over="ignore", invalid="ignore"):
        speed = float(np.max(np.abs(rate) / (1.0 + np.abs(y0)))) if rate.size else 0.0
    if not (math.isfinite(speed) and speed > 0.0):
        return h_max
    return min(h_max, INITIAL_STEP_FRACTION / speed)


def simulate(dynamics, state, method, *, t_end: float, interval: float, h: float, tolerance: float = 0.0,
             solver=None, compiled: bool | None = None):
    """Advance over ``[0, t_end]``, recording the state every ``interval``.

    With ``tolerance > 0`` each interval steps adaptively (``h`` the largest
    step), starting from where the previous interval's controller left off.

    Returns
    -------
    times : ndarray, shape (m + 1,)
        ``i * interval`` from the integer counter ``i`` (the last may be
        shortened to end exactly at ``t_end``).
    states : list of states, length m + 1
    """
    n_intervals = substep_count(t_end, interval)
    times = np.minimum(np.arange(n_intervals + 1) * interval, t_end)
    times[-1] = t_end
    states = [state]
    proposal = StepProposal()
    for i in range(n_intervals):
        result = advance(dynamics, state, method, times[i + 1] - times[i], h, tolerance=tolerance,
                         proposal=proposal, solver=solver, compiled=compiled)
        state, proposal = result.state, result.proposal
        states.append(state)
    return times, states

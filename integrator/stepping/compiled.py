"""Compiled stepping: a whole interval of a mass-spring scene in one kernel call (a plan's :class:`Kernel`).

The Python side of :mod:`integrator.kernels`: it packs a system into the
kernels' named tuples of plain arrays once (:func:`scene_arrays`, kept with the
system, :class:`KernelArrays`), hands the state over once per interval, reads it back
once, and turns a kernel's status into the same
:class:`~integrator.errors.StepFailure` the numpy path raises. The tuples'
classes and the status codes are the loaded kernel package's
(:func:`integrator.compiled.kernels`), the ones its compiled code knows.
Which methods have a compiled form is declared by the
method (``compiled``); the method calls its own kernel
(``compiled_interval`` / ``run_compiled_adaptive``). The numpy path stays the
readable reference: the tests compare every kernel with it.
"""

from __future__ import annotations

import numpy as np

from ..compiled import kernels
from ..errors import StepFailure
from ..linalg import factorizations
from ..linalg.factorizations import SolveMemory
from ..linalg.policies import CG_MAX_ITERATIONS, policy_of
from ..methods.base import MAX_HALVINGS
from ..methods.core import LinearCache
from ..model.state import SecondOrderState
from ..model.system import driven_springs
from .guard import ENERGY_GAIN_LIMIT, LINEARIZATION_LIMIT, halving_advice
from .plan import Kernel

#: Prepared interval calls kept per system (one per method it was stepped with; more are made again).
MAX_PREPARED_INTERVALS = 16


class KernelArrays:
    """The kernels' arrays of a system, per kernel, spring Jacobian and CG settings, and the calls prepared
    with them (the system's derived data)."""

    def __init__(self, system):
        self.arrays: dict[tuple, tuple] = {}
        #: by the method's ``id``: ``(method, scene arrays, its compiled_interval)``
        self.intervals: dict[int, tuple] = {}
        #: by the scene arrays' ``id``: ``(scene arrays, the observables' prepared call)``
        self.observables: dict[int, tuple] = {}
        #: by the plan's ``id``: its :class:`CompiledFixedInterval`
        self.fixed_intervals: dict[int, CompiledFixedInterval] = {}


def scene_arrays(system, kernel: Kernel, solver=None, *, definite: bool = False):
    """``(scene, layout)``: the kernels' view of ``system`` for ``kernel``, built once per system.

    ``scene`` is a :class:`~integrator.kernels.data.KernelScene`, with the
    index of every Jacobian entry in the storage precomputed; ``layout`` a
    :class:`~integrator.kernels.data.MatrixLayout`: where the free dofs'
    matrix ``M - tau df/dv - tau^2 df/dx`` lives (dense row-major, LAPACK's
    band storage, particle blocks, or CSR). ``definite``: the springs'
    definite Jacobian.
    """
    cg = compiled_cg_settings(solver) if kernel is Kernel.CG else (0.0, 0)
    key = (kernel, definite, cg)
    cache = system.derived(KernelArrays).arrays
    found = cache.get(key)
    if found is None:
        found = cache[key] = _build(system, kernel, cg, definite)
    return found


def _build(system, kernel: Kernel, cg, definite: bool):
    k = kernels()
    scene = system.scene
    dim, ndof = scene.dim, system.ndof
    free = system.free_dofs
    n_free = free.size
    free_index = np.full(ndof, -1, dtype=np.int64)
    free_index[free] = np.arange(n_free)
    band = system.derived(LinearCache).band_layout
    lower, upper = band.lower, band.upper
    values = 0
    if kernel is Kernel.BANDED:
        kind, rows = k.BANDED, 2 * lower + upper + 1
        size = rows * n_free

        def slot(r, c):
            return np.where((r >= 0) & (c >= 0), c * rows + lower + upper + r - c, -1)
    elif kernel is Kernel.BLOCK_TRIDIAGONAL:
        kind = k.BLOCK_TRIDIAGONAL
        lower = upper = 2 * dim - 1  # the fallback band holds every entry of three block diagonals
        values = 3 * n_free * dim  # (n_free / dim) block rows of three dim x dim blocks
        size = 2 * values + (2 * lower + upper + 1) * n_free  # the blocks, their copy, the fallback band

        def slot(r, c):
            which = c // dim - r // dim + 1
            index = ((r // dim * 3 + which) * dim + r % dim) * dim + c % dim
            return np.where((r >= 0) & (c >= 0), index, -1)
    elif kernel is Kernel.CG:
        pattern = system.pattern
        kind, values = k.CSR, int(pattern.free_indices.size)
        size = values + 6 * n_free  # the values, then CG's inverse diagonal and work vectors
        keys = np.repeat(np.arange(n_free), np.diff(pattern.free_indptr)) * n_free + pattern.free_indices

        def slot(r, c):
            return np.where((r >= 0) & (c >= 0), np.searchsorted(keys, r * n_free + c), -1)
    else:
        kind, size = k.DENSE, n_free * n_free

        def slot(r, c):
            return np.where((r >= 0) & (c >= 0), r * n_free + c, -1)

    axes = np.arange(dim)
    springs = scene.springs
    if springs is not None and springs.pairs.size:
        pairs = springs.pairs.astype(np.int64)
        spring = np.stack([springs.stiffness, springs.rest_length, springs.damping], axis=1)
    else:
        pairs, spring = np.zeros((0, 2), dtype=np.int64), np.zeros((0, 3))
    ends = [(pairs[:, 0], pairs[:, 0]), (pairs[:, 0], pairs[:, 1]), (pairs[:, 1], pairs[:, 0]), (pairs[:, 1], pairs[:, 1])]
    slots = np.full((pairs.shape[0], 4, dim * dim), -1, dtype=np.int64)
    for block, (a, b) in enumerate(ends):
        rows_ = free_index[a[:, None, None] * dim + axes[None, :, None]]
        cols_ = free_index[b[:, None, None] * dim + axes[None, None, :]]
        slots[:, block, :] = slot(*np.broadcast_arrays(rows_, cols_)).reshape(pairs.shape[0], dim * dim)
    lines = scene.penalty_lines
    if lines is not None:
        line_particles = lines.particles.astype(np.int64)
        line_data = np.concatenate([lines.points, lines.directions, lines.stiffness[:, None]], axis=1)
        rows_ = free_index[line_particles[:, None, None] * dim + axes[None, :, None]]
        cols_ = free_index[line_particles[:, None, None] * dim + axes[None, None, :]]
        line_slots = slot(*np.broadcast_arrays(rows_, cols_)).reshape(-1, dim * dim).astype(np.int64)
    else:
        line_particles, line_data = np.zeros(0, dtype=np.int64), np.zeros((0, 2 * dim + 1))
        line_slots = np.zeros((0, dim * dim), dtype=np.int64)
    diagonal = slot(free_index, free_index).astype(np.int64)
    gravity = (np.zeros(ndof) if scene.gravity is None
               else (scene.mass[:, None] * scene.gravity[None, :]).ravel())
    loaded = scene.loaded_particles.astype(np.int64)
    drive_springs = driven_springs(scene)
    if kind == k.CSR:
        indptr, indices = system.pattern.free_indptr.astype(np.int64), system.pattern.free_indices.astype(np.int64)
    else:
        indptr, indices = np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    arrays = k.KernelScene(
        pairs=pairs, spring=np.ascontiguousarray(spring), line_particles=line_particles,
        line_data=np.ascontiguousarray(line_data), mass=system.mass_per_dof.astype(float), gravity=gravity,
        free_index=free_index, dim=int(dim), loaded=loaded, drive_springs=drive_springs,
        linear_damping=float(scene.linear_damping), definite=bool(definite), spring_slots=slots,
        diagonal_slots=diagonal, line_slots=line_slots, csr_indptr=indptr, csr_indices=indices,
        cg_settings=k.CGSettings(rtol=float(cg[0]), max_iterations=int(cg[1]),
                                 loosest=float(max(cg[0], factorizations.CG_LOOSEST_RTOL)),
                                 forcing=float(max(cg[0], factorizations.NEWTON_FORCING))),
        guard=k.GuardLimits(energy_gain=float(ENERGY_GAIN_LIMIT), linearization=float(LINEARIZATION_LIMIT)),
        counters=np.zeros(3, dtype=np.int64),
        cg_memory=np.zeros(k.CG_SOLUTIONS + (2 * n_free if kind == k.CSR else 0)))
    layout = k.MatrixLayout(kind=int(kind), n_free=int(n_free), lower=int(lower), upper=int(upper), size=int(size),
                            values=int(values), dim=int(dim))
    return arrays, layout


def compiled_cg_settings(solver) -> tuple[float, int]:
    """``(rtol, maxiter)`` of the kernels' Jacobi-CG: the policy's tolerance, the planner's iteration cap."""
    policy = policy_of(solver)
    return float(policy.rtol), int(CG_MAX_ITERATIONS)


def _reason(k, status: int) -> str:
    """What a kernel status says went wrong, for the StepFailure message."""
    reasons = {k.SINGULAR: "the implicit matrix is singular", k.NOT_FINITE: "produced a non-finite state",
               k.DIVERGED: "a diverging step (its own check, or Newton's iteration)",
               k.NOT_PHYSICAL: "a step that is not physical (it created energy, or its springs left the step's "
                               "linearization: integrator.stepping.guard)"}
    return reasons.get(status, f"kernel status {status}")


def cg_budget_message(where: str, iterations: int, budget: int) -> str:
    """The refusal of an interval whose conjugate gradients took more iterations than the work limit pays for."""
    return (f"{where}: the conjugate gradients took {iterations} iterations, more than the {budget} that `max_work` "
            "leaves for them (they converge slowly: a stiff or large scene at this step); raise `h`, shorten the "
            "communication step, or raise `max_work`")


def _drag(dynamics) -> np.ndarray:
    return _kernel_drag(dynamics.system, dynamics.drag)


def _kernel_drag(system, drag: np.ndarray | None) -> np.ndarray:
    """The flat force array the kernels take: ``drag``, or zeros for no input force."""
    return np.zeros(system.loaded_particles.size * system.scene.dim) if drag is None else drag


class CompiledSolveFailure(StepFailure):
    """The kernels' CG did not converge: the caller steps the interval again on the numpy path (SuperLU fallback)."""


def _count_from_zero(k, scene, cg_budget: int, local_error: float = 0.0, memory: SolveMemory | None = None) -> None:
    """The scene's counters at zero, with the interval's budget of CG iterations; CG's memory set to ``memory``
    (None: cleared), and ``local_error`` (its mass scale, :func:`lightest_solved_mass`; 0: every solve to CG's
    ``rtol``) set.

    Raises
    ------
    ValueError
        If ``memory``'s solutions are not vectors of the scene's free dofs.
    """
    counters = scene.counters
    counters[k.CG_ITERATIONS] = counters[k.CG_FAILURES] = 0
    counters[k.CG_ITERATION_BUDGET] = cg_budget
    cg = scene.cg_memory
    cg[k.CG_LOCAL_ERROR] = local_error
    cg[k.CG_REMEMBERED] = 0.0
    if memory is None or not local_error > 0:
        return
    free = (cg.shape[0] - k.CG_SOLUTIONS) // 2
    memory.checked(free)
    newest, older = k.CG_SOLUTIONS, k.CG_SOLUTIONS + free
    cg[k.CG_NEWEST_TAU], cg[newest:older] = memory.taus[-1], memory.solutions[-1]
    if len(memory.taus) == 2:
        cg[k.CG_OLDER_TAU], cg[older:] = memory.taus[0], memory.solutions[0]
    cg[k.CG_REMEMBERED] = float(len(memory.taus))


def _kept_memory(k, scene) -> SolveMemory | None:
    """The CG memory an interval left in the scene's arrays (:func:`_count_from_zero` reads it back in)."""
    cg = scene.cg_memory
    remembered = int(cg[k.CG_REMEMBERED])
    if not cg[k.CG_LOCAL_ERROR] > 0 or remembered == 0:
        return None
    free = (cg.shape[0] - k.CG_SOLUTIONS) // 2
    newest, older = k.CG_SOLUTIONS, k.CG_SOLUTIONS + free
    if remembered == 1:
        return SolveMemory((float(cg[k.CG_NEWEST_TAU]),), (cg[newest:older].copy(),))
    return SolveMemory((float(cg[k.CG_OLDER_TAU]), float(cg[k.CG_NEWEST_TAU])),
                       (cg[older:].copy(), cg[newest:older].copy()))


def lightest_solved_mass(plan, system, method) -> float:
    """The smallest free mass, where CG's stopping rule may follow ``method``'s own error on ``plan``: the solve
    is CG (compiled, or numpy's) under the default policy and the method linearized implicit Euler (first
    order, one solve a step); else 0 (every solve to ``rtol``). The rule's mass scale is
    :data:`~integrator.linalg.factorizations.CG_LOCAL_ERROR_FRACTION` times half of it (:func:`jacobi_cg`)."""
    if getattr(method, "name", None) != "implicit_euler" or (plan.compiled and plan.kernel is not Kernel.CG):
        return 0.0
    if plan.linear is None or policy_of(plan.linear.policy).kind != "auto":
        return 0.0  # (a caller's own CG policy gets the tolerance it asked for)
    free_mass = system.mass_per_dof[system.free_dofs]
    lightest = float(free_mass.min()) if free_mass.size else 0.0
    return lightest if lightest > 0 else 0.0


def _run(call, plan, dynamics, cg_budget: int):
    scene, layout = scene_arrays(dynamics.system, plan.kernel, plan.linear.policy if plan.linear else None,
                                 definite=plan.definite_jacobian)
    k = kernels()
    _count_from_zero(k, scene, cg_budget)
    outcome = call(scene, layout)
    return outcome, int(scene.counters[k.CG_ITERATIONS]), int(scene.counters[k.CG_FAILURES])


def compiled_interval_growth(plan, system, drag, before, after, seconds: float) -> tuple[float, float]:
    """:meth:`~integrator.model.system.MassSpringSystem.interval_growth` under ``drag`` (a checked flat array, or
    None) by the kernels (a few us, not numpy's 90)."""
    scene, _ = scene_arrays(system, plan.kernel, plan.linear.policy if plan.linear else None,
                            definite=plan.definite_jacobian)
    return kernels().interval_growth(before.flat_view(), after.flat_view(), float(seconds),
                                     _kernel_drag(system, drag), scene)


def compiled_observables(plan, system, state) -> tuple[float, float, float]:
    """``(kinetic, potential, max_strain)`` of ``state`` by the kernels, with the arrays of ``plan``'s kernel:
    :meth:`~integrator.model.system.MassSpringSystem.energy` and
    :func:`~integrator.model.builders.max_strain` in about 5 us instead of numpy's 60 on ``chain:200``."""
    scene, _ = scene_arrays(system, plan.kernel, plan.linear.policy if plan.linear else None,
                            definite=plan.definite_jacobian)
    prepared = system.derived(KernelArrays).observables
    found = prepared.get(id(scene))
    if found is None or found[0] is not scene:
        found = prepared[id(scene)] = (scene, kernels().observables.prepared(scene=scene))
    return found[1](state.flat_view())


def _interval_call(plan, system, method):
    """``(scene arrays, run)``: ``method``'s compiled interval on ``plan``'s arrays, prepared once per system and
    method (:meth:`~integrator.methods.base.Method.compiled_interval`)."""
    scene, layout = scene_arrays(system, plan.kernel, plan.linear.policy if plan.linear else None,
                                 definite=plan.definite_jacobian)
    prepared = system.derived(KernelArrays).intervals
    found = prepared.get(id(method))
    if found is None or found[0] is not method or found[1] is not scene:
        if len(prepared) >= MAX_PREPARED_INTERVALS:
            prepared.clear()
        found = prepared[id(method)] = (method, scene, method.compiled_interval(kernels(), scene, layout))
    return scene, found[2]


class CompiledFixedInterval:
    """A plan's fixed substeps in one kernel call, with what does not change between calls worked out once.

    A co-simulation steps the same system with the same method and communication step every
    time: the scene arrays, the prepared call, the interval's price in work units and the CG
    iterations left to it under ``max_work`` are then the same (kept per system,
    :func:`kept_fixed_interval`), and a call only hands the state over.
    """

    def __init__(self, plan, system, method, max_work: float, work: float, cg_budget: int):
        self.plan, self.method, self.max_work = plan, method, max_work
        self.work, self.cg_budget = work, cg_budget
        self.scene, self.run = _interval_call(plan, system, method)
        self.system = system
        self.lightest = lightest_solved_mass(plan, system, method)
        self.no_drag = np.zeros(system.scene.loaded_particles.size * system.scene.dim)

    def __call__(self, state, drag, memory: SolveMemory | None = None):
        """``(state, rejected, at rest, CG iterations, CG's memory)`` after the plan's substeps from ``state`` under
        ``drag`` (an array, or None), CG starting from ``memory`` (the last interval's; None: a cold start).

        Raises
        ------
        StepFailure
            With the substep and the reason, as the numpy path; ``state`` is untouched.
            :class:`CompiledSolveFailure` when the kernels' CG failed.
        """
        y = state.flat()
        k = kernels()
        _count_from_zero(k, self.scene, self.cg_budget, 0.5 * factorizations.CG_LOCAL_ERROR_FRACTION * self.lightest,
                         memory)
        plan = self.plan
        status, done, rejected, at_rest = self.run(y, plan.substeps, plan.step, self.no_drag if drag is None else drag)
        if status != k.OK:
            _raise_interval_failure(k, status, done, plan, self.method, self.scene, self.cg_budget,
                                    advice=lambda smallest, not_physical: halving_advice(
                                        self.system.bind(drag), state, smallest, not_physical=not_physical))
        kept = _kept_memory(k, self.scene) if self.lightest > 0 else None
        return (SecondOrderState.from_flat(y), rejected, bool(at_rest), int(self.scene.counters[k.CG_ITERATIONS]),
                kept)


def kept_fixed_interval(plan, system, method, max_work: float) -> CompiledFixedInterval | None:
    """The :class:`CompiledFixedInterval` of ``plan`` and ``method`` on ``system`` under ``max_work`` made before
    (plans are the system's own, so the same plan object comes back while nothing changed), or None."""
    found = system.derived(KernelArrays).fixed_intervals.get(id(plan))
    if found is None or found.plan is not plan or found.method is not method or found.max_work != max_work:
        return None
    return found


def keep_fixed_interval(plan, system, method, max_work: float, work: float, cg_budget: int) -> CompiledFixedInterval:
    """A new :class:`CompiledFixedInterval`, kept with ``system`` for :func:`kept_fixed_interval`."""
    prepared = system.derived(KernelArrays).fixed_intervals
    if len(prepared) >= MAX_PREPARED_INTERVALS:
        prepared.clear()
    found = prepared[id(plan)] = CompiledFixedInterval(plan, system, method, max_work, work, cg_budget)
    return found


def _raise_interval_failure(k, status: int, done: int, plan, method, scene, cg_budget: int, advice=None):
    """The StepFailure of a compiled fixed interval that stopped with ``status`` after ``done`` substeps
    (``advice(smallest piece, not physical)``: what to do about a step refused in its smallest pieces,
    :func:`.guard.halving_advice`)."""
    n, dt = plan.substeps, plan.step
    iterations, cg_failures = int(scene.counters[k.CG_ITERATIONS]), int(scene.counters[k.CG_FAILURES])
    if status == k.WORK_EXCEEDED:
        raise StepFailure(cg_budget_message(f"substep {done + 1} of {n}", iterations, cg_budget))
    if plan.kernel is Kernel.CG and (cg_failures or status == k.SINGULAR):
        raise CompiledSolveFailure(f"compiled CG failed at substep {done + 1} of {n}")
    if status == k.NOT_FINITE:
        raise StepFailure(f"substep {done + 1} of {n}: {method.name} produced a non-finite state (step {dt:g} s)")
    where = "" if method.explicit else f", even in {2 ** MAX_HALVINGS} pieces"
    told = None
    if advice is not None and not method.explicit and status in (k.NOT_PHYSICAL, k.SINGULAR):
        told = advice(dt / 2 ** MAX_HALVINGS, status == k.NOT_PHYSICAL)
    raise StepFailure(f"substep {done + 1} of {n}: {_reason(k, status)} ({method.name}, step {dt:g} s{where}); "
                      + ("reduce `h`" if told is None else told))


def advance_compiled_adaptive(plan, dynamics, state, method, H: float, first_step: float, proposal, *,
                              min_step_fraction: float, max_trials: int, cg_budget: int):
    """An adaptive interval over ``H`` in one kernel call; returns ``(state, accepted, rejected, proposal, CG iterations)``.

    Raises StepFailure with the numpy path's messages when the step falls
    below ``min_step_fraction * H`` or more than ``max_trials`` steps are tried
    (:class:`CompiledSolveFailure` when the kernels' CG failed on the way).
    """
    y = state.flat()
    k = kernels()
    tolerance = plan.tolerance
    (status, accepted, rejected, next_proposal), iterations, cg_failures = _run(
        lambda scene, layout: method.run_compiled_adaptive(
            k, y, H, plan.step, first_step, proposal, tolerance, _drag(dynamics), scene, layout,
            min_step_fraction, max_trials), plan, dynamics, cg_budget)
    if status == k.WORK_EXCEEDED:
        raise StepFailure(cg_budget_message(f"adaptive {method.name}, {accepted + rejected} trial steps", iterations,
                                            cg_budget))
    if status != k.OK and plan.kernel is Kernel.CG and cg_failures:
        raise CompiledSolveFailure(f"compiled CG failed {cg_failures} times in an adaptive interval")
    if status == k.STEP_TOO_SMALL:
        raise StepFailure(
            f"adaptive {method.name}: the step fell to {next_proposal.step:g} s after {accepted} accepted and "
            f"{rejected} rejected steps in the interval of {H:g} s; the tolerance {tolerance:g} cannot be met")
    if status == k.TOO_MANY_STEPS:
        raise StepFailure(f"adaptive {method.name}: more than {max_trials} steps in one interval of {H:g} s at "
                          f"tolerance {tolerance:g} (what `max_work` allows); loosen the tolerance, shorten the "
                          "communication step, or raise `max_work`")
    return SecondOrderState.from_flat(y), accepted, rejected, next_proposal, iterations

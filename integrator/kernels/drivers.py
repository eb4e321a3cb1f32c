"""The interval drivers: fixed steps halved while they diverge, and the one adaptive accept/reject loop.

The method kernels take one step (:mod:`.rosenbrock`, :mod:`.explicit`, :mod:`.extrapolation`);
these loops are the same for every family. A fixed-step family's *piece* takes a step from ``y``
in place and returns a status: OK, DIVERGED (``y`` untouched, for the driver to halve) or a
failure. An adaptive family's *attempt* tries a step from ``y``, judges it with its controller,
advances ``y`` in place when it accepts, and returns the common result ``(accept, proposed next
step, error, order)``, the last two the controller's memory: the PI controller's last accepted
error or the extrapolation's next column (the other one 0).

Which family steps is said by which of the coefficient arguments is given (the others are None):
numba prunes the branches of an argument that is None when it compiles, so each family gets its
own compiled driver holding only its own step, from one source. (An integer family code would be
a value known only at run time: every family's step would then be typed and compiled together,
with placeholder coefficients for the others. Passing the step function itself would do it too,
but a function taking a function as argument is not cached by numba.)
"""

import numpy as np

from .control import finite
from .data import (CG_FAILURES, CG_ITERATION_BUDGET, CG_ITERATIONS, CG_LOCAL_ERROR, CG_SOLUTIONS, DIVERGED, NOT_FINITE,
                   NOT_PHYSICAL, OK, SINGULAR, STEP_TOO_SMALL, TOO_MANY_STEPS, WORK_EXCEEDED)
from .esdirk import esdirk_attempt, esdirk_piece, esdirk_workspace
from .explicit import explicit_rk_attempt, explicit_rk_workspace
from .extrapolation import extrapolation_attempt, extrapolation_piece, extrapolation_workspace
from .guard import corrected_physical, physical
from .rosenbrock import implicit_euler_correction, rosenbrock_attempt, rosenbrock_piece, rosenbrock_workspace

#: A step this close to the rest of the interval is the last one, shortened or stretched to end at it.
LAST_STEP_SLACK = 1e-12


def trial_step(interval, elapsed, dt):
    """``(last, trial)``: the next step to try, shortened to end exactly at the interval's end."""
    remaining = interval - elapsed
    last = dt >= remaining * (1.0 - LAST_STEP_SLACK)
    return last, (remaining if last else dt)


def next_step_size(accept, proposed, trial, dt, last, h_max):
    """:func:`integrator.stepping.execute.execute`'s next step: an accepted, shortened last step grows from ``dt``."""
    if accept:
        return min(h_max, max(trial, dt if last else 0.0) * (proposed / trial))
    return proposed


def over_budget(scene):
    """Whether the conjugate gradients took more iterations than the caller's budget (see the data module)."""
    return scene.counters[CG_ITERATIONS] > scene.counters[CG_ITERATION_BUDGET]


def halving_interval(y, steps, h, max_halvings, drag, scene, layout, rosenbrock=None, extrapolation=None,
                     esdirk=None):
    """``steps`` fixed steps of ``h``, a failed piece replaced by its two halves, at most ``max_halvings`` deep.

    Depth first, as a stack: the numpy executor's recursion
    (:func:`integrator.stepping.execute._substep`). A piece fails when it diverges (the
    method's own check: RODAS4's estimate, the extrapolation's table, ESDIRK's Newton
    iteration), its matrix is singular, or its state is not finite or not physical
    (:func:`.guard.physical`, with the linearization's check for the linearized methods);
    implicit Euler's piece refused as not physical is first corrected by one Newton iteration
    (:func:`.rosenbrock.implicit_euler_correction`, counted in ``rejected``) and halved only if the
    corrected one fails too (:func:`.guard.corrected_physical`); a failed piece leaves ``y`` as it
    was, and CG's memory of the last solutions too (the memory measures implicit Euler's error by
    the steps taken: :func:`.cg.jacobi_cg`; a corrected piece's is its corrected velocity change).
    A failing compiled CG ends the interval at once (the caller takes the numpy path).

    Parameters
    ----------
    y : ndarray, shape (2 ndof,)
        The state, advanced in place.
    steps : int
    h : float
    max_halvings : int
    drag : ndarray, shape (dim,)
    scene : KernelScene
    layout : MatrixLayout
    rosenbrock : RosenbrockCoefficients, optional
    extrapolation : ExtrapolationSettings, optional
    esdirk : EsdirkCoefficients, optional
        The method: exactly one of the three.

    Returns
    -------
    status : int
        OK, or the last piece's failure after the last halving: SINGULAR, DIVERGED, NOT_FINITE,
        NOT_PHYSICAL.
    done : int
        The steps completed.
    rejected : int
        Pieces replaced by halves.
    at_rest : bool
        No Rosenbrock stage solved anything; ESDIRK: the last solve solved nothing (always True
        for the extrapolation, which does not tell).
    """
    n2 = y.shape[0]
    n = n2 // 2
    if rosenbrock is not None:
        rosenbrock_work = rosenbrock_workspace(n, scene, layout, rosenbrock.m.shape[0])
    if extrapolation is not None:
        extrapolation_work = extrapolation_workspace(n, scene, layout, extrapolation.order)
    if esdirk is not None:
        esdirk_work = esdirk_workspace(n, scene, layout, esdirk.a.shape[0])
    before, refused = np.empty(n2), np.empty(n2)
    memory = scene.cg_memory
    remembering = memory[CG_LOCAL_ERROR] > 0.0
    memory_before = np.empty(memory.shape[0] if remembering else 0)
    sizes = np.empty(max_halvings + 2)
    depths = np.empty(max_halvings + 2, dtype=np.int64)
    solved = False
    rejected = 0
    for step in range(steps):
        top = 0
        sizes[0], depths[0] = h, 0
        while top >= 0:
            piece, depth = sizes[top], depths[top]
            for k in range(n2):
                before[k] = y[k]
            for k in range(memory_before.shape[0]):
                memory_before[k] = memory[k]
            if rosenbrock is not None:
                status, moved = rosenbrock_piece(y, piece, rosenbrock, drag, scene, layout, rosenbrock_work)
                solved = solved or moved
            if extrapolation is not None:
                status = extrapolation_piece(y, piece, extrapolation.order, drag, scene, layout, extrapolation_work)
            if esdirk is not None:
                status, solved = esdirk_piece(y, piece, esdirk, drag, scene, layout, esdirk_work)
            if over_budget(scene):
                return WORK_EXCEEDED, step, rejected, not solved
            if scene.counters[CG_FAILURES] > 0:
                return SINGULAR, step, rejected, not solved
            if status == OK and not finite(y):
                status = NOT_FINITE
            elif status == OK and not physical(before, y, piece, drag, scene, esdirk is None):
                status = NOT_PHYSICAL
            if status == OK:
                top -= 1
                continue
            if status == NOT_PHYSICAL and rosenbrock is not None and rosenbrock.corrects:
                for k in range(n2):
                    refused[k] = y[k]
                corrected = implicit_euler_correction(before, y, piece, drag, scene, layout, rosenbrock_work)
                if over_budget(scene):
                    return WORK_EXCEEDED, step, rejected, not solved
                if scene.counters[CG_FAILURES] > 0:
                    return SINGULAR, step, rejected, not solved
                if corrected == OK and finite(y) and corrected_physical(before, refused, y, piece, drag, scene):
                    rejected += 1
                    if remembering:  # (the refused step's solution, the newest, becomes the corrected step's)
                        for k in range(n):
                            i = scene.free_index[k]
                            if i >= 0:
                                memory[CG_SOLUTIONS + i] += y[n + k] - refused[n + k]
                    top -= 1
                    continue
            for k in range(n2):
                y[k] = before[k]
            for k in range(memory_before.shape[0]):
                memory[k] = memory_before[k]
            if depth < max_halvings:
                rejected += 1
                sizes[top], depths[top] = 0.5 * piece, depth + 1  # the second half, run after the first
                top += 1
                sizes[top], depths[top] = 0.5 * piece, depth + 1
            else:
                return status, step, rejected, not solved
    return OK, steps, rejected, not solved


def adaptive_interval(y, control, drag, scene, layout, rosenbrock=None, butcher=None, extrapolation=None,
                      esdirk=None):
    """Adaptive stepping over ``control.interval``, in place: :func:`integrator.stepping.execute.execute`'s loop.

    Each trial step is shortened to end exactly at the interval's end; the
    method's step accepts or rejects itself and proposes the next step
    (:func:`next_step_size`); a rejected step below ``min_step_fraction`` of
    the interval, or more than ``max_trials`` trials, end the interval.

    Parameters
    ----------
    y : ndarray, shape (2 ndof,)
        The state, advanced in place.
    control : AdaptiveControl
    drag : ndarray, shape (dim,)
    scene : KernelScene
    layout : MatrixLayout
    rosenbrock : RosenbrockCoefficients, optional
    butcher : ButcherCoefficients, optional
    extrapolation : ExtrapolationSettings, optional
    esdirk : EsdirkCoefficients, optional
        The method: exactly one of the four.

    Returns
    -------
    status : int
        OK, STEP_TOO_SMALL or TOO_MANY_STEPS.
    accepted, rejected : int
    step : float
        The next step proposed.
    error, order : float, int
        The controller's memory: the PI controller's error (Rosenbrock and Runge-Kutta) or the
        extrapolation's next column, the other 0.
    """
    n = y.shape[0] // 2
    if rosenbrock is not None:
        rosenbrock_work = rosenbrock_workspace(n, scene, layout, rosenbrock.a.shape[0])
    if butcher is not None:
        butcher_work = explicit_rk_workspace(y, drag, scene, butcher)
    if extrapolation is not None:
        extrapolation_work = extrapolation_workspace(n, scene, layout, extrapolation.max_order)
    if esdirk is not None:
        esdirk_work = esdirk_workspace(n, scene, layout, esdirk.a.shape[0])
    interval, h_max, tolerance = control.interval, control.h_max, control.tolerance
    dt = min(control.first_step, h_max)
    error, order = control.error, control.order
    elapsed = 0.0
    accepted = rejected = 0
    # (not the constant False: numba would type the first attempt's argument as that
    # literal, the later ones' as bool, and compile the attempt twice)
    after_rejection = rejected > 0
    while elapsed < interval:
        last, trial = trial_step(interval, elapsed, dt)
        if rosenbrock is not None:
            accept, proposed, error, order = rosenbrock_attempt(y, trial, error, after_rejection, tolerance, rosenbrock,
                                                         drag, scene, layout, rosenbrock_work)
        if butcher is not None:
            accept, proposed, error, order = explicit_rk_attempt(y, trial, error, after_rejection, tolerance, butcher,
                                                                 drag, scene, butcher_work)
        if extrapolation is not None:
            accept, proposed, error, order = extrapolation_attempt(y, trial, order, after_rejection, tolerance,
                                                                   extrapolation, drag, scene, layout,
                                                                   extrapolation_work)
        if esdirk is not None:
            accept, proposed, error, order = esdirk_attempt(y, trial, error, after_rejection, tolerance, esdirk, drag,
                                                            scene, layout, esdirk_work)
        if over_budget(scene):
            return WORK_EXCEEDED, accepted, rejected, dt, error, order
        dt = next_step_size(accept, proposed, trial, dt, last, h_max)
        if accept:
            elapsed = interval if last else elapsed + trial
            accepted += 1
            after_rejection = False
        else:
            rejected += 1
            after_rejection = True
            if dt < control.min_step_fraction * interval:
                return STEP_TOO_SMALL, accepted, rejected, dt, error, order
        if accepted + rejected > control.max_trials:
            return TOO_MANY_STEPS, accepted, rejected, dt, error, order
    return OK, accepted, rejected, dt, error, order

"""Two-step BDF, linearized, over an interval (:class:`integrator.methods.bdf2.BDF2`)."""

import numpy as np

from .control import finite
from .data import NOT_FINITE, NOT_PHYSICAL, OK, SINGULAR, WORK_EXCEEDED
from .drivers import halving_interval, over_budget
from .factorizations import factor
from .forces import assemble, spring_blocks, weight_into, weighted_rate
from .guard import physical
from .linear_implicit import stage_solve
from .rosenbrock import rosenbrock_piece, rosenbrock_workspace


def bdf2_fixed(y, steps, h, max_halvings, drag, scene, layout, startup):
    """BDF2 over ``steps`` steps of ``h``, started by a Rosenbrock step of the ``startup`` tableau (SDIRK2).

    Step ``n + 1`` solves ``(I - 2h/3 J) K = f(y_n) + (y_n - y_{n-1}) / (2h)`` and
    takes ``y_{n+1} = y_n + (2h/3) K``. A step that fails (a singular matrix, a
    state not finite or not physical, :func:`.guard.physical`) is redone as two
    startup steps of ``h / 2``, each halved in turn as it fails
    (:func:`.drivers.halving_interval`), and BDF2 starts again after them: the
    numpy executor's split, whose pieces restart the history.

    Parameters
    ----------
    y : ndarray, shape (2 ndof,)
        The state, advanced in place.
    max_halvings : int
    startup : RosenbrockCoefficients
        Unguarded (its own estimate is not asked).

    Returns
    -------
    status : int
        OK, or the failure after the last halving: SINGULAR, NOT_FINITE, NOT_PHYSICAL.
    done : int
        The steps completed.
    rejected : int
        Steps and pieces redone in halves.
    at_rest : bool
        Whether no step solved anything.
    """
    n2 = y.shape[0]
    n = n2 // 2
    before, history = np.empty(n2), np.empty(n2)
    work = rosenbrock_workspace(n, scene, layout, startup.m.shape[0])
    linear = work.linear
    rate, difference, weighted, stage = np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2)
    tau = 2.0 * h / 3.0
    solved = False
    started = False  # whether history holds y_{n-1} at the spacing h
    rejected = 0
    for step in range(steps):
        for k in range(n2):
            before[k] = y[k]
        if started:
            status = OK
            weighted_rate(y, drag, scene, linear.f, rate)
            spring_blocks(y[:n], y[n:], scene, linear.K, linear.D)
            assemble(linear.K, linear.D, tau, scene, layout, linear.storage[0])
            if factor(linear.storage[0], layout, linear.pivots[0], scene) != OK:
                status = SINGULAR
            else:
                for k in range(n2):
                    difference[k] = (y[k] - history[k]) / (2.0 * h)
                weight_into(difference, scene.mass, weighted)
                for k in range(n2):
                    weighted[k] = rate[k] + weighted[k]
                if stage_solve(weighted, tau, linear.storage[0], linear.pivots[0], scene, layout, linear, stage):
                    solved = True
                for k in range(n2):
                    y[k] = y[k] + tau * stage[k]
        else:
            status, moved = rosenbrock_piece(y, h, startup, drag, scene, layout, work)
            solved = solved or moved
        if over_budget(scene):
            return WORK_EXCEEDED, step, rejected, not solved
        if status == OK and not finite(y):
            status = NOT_FINITE
        elif status == OK and not physical(before, y, h, drag, scene, True):
            status = NOT_PHYSICAL
        if status == OK:
            for k in range(n2):
                history[k] = before[k]
            started = True
            continue
        for k in range(n2):
            y[k] = before[k]
        if max_halvings == 0:
            return status, step, rejected, not solved
        status, _, pieces_rejected, at_rest = halving_interval(y, 2, 0.5 * h, max_halvings - 1, drag, scene, layout,
                                                               rosenbrock=startup)
        rejected += 1 + pieces_rejected
        solved = solved or not at_rest
        if status != OK:
            return status, step, rejected, not solved
        started = False
    return OK, steps, rejected, not solved

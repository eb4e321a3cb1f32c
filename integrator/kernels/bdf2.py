"""Two-step BDF, linearized, over an interval (:class:`integrator.methods.bdf2.BDF2`)."""

import numpy as np

from .control import finite
from .data import NOT_FINITE, OK, SINGULAR
from .factorizations import factor
from .forces import assemble, spring_blocks, weight_into, weighted_rate
from .linear_implicit import stage_solve
from .rosenbrock import rosenbrock_piece, rosenbrock_workspace


def bdf2_fixed(y, steps, h, drag, scene, layout, startup):
    """BDF2 over ``steps`` steps of ``h``, the first a Rosenbrock step of the ``startup`` tableau (SDIRK2).

    Step ``n + 1`` solves ``(I - 2h/3 J) K = f(y_n) + (y_n - y_{n-1}) / (2h)`` and
    takes ``y_{n+1} = y_n + (2h/3) K``.

    Parameters
    ----------
    y : ndarray, shape (2 ndof,)
        The state, advanced in place.
    startup : RosenbrockCoefficients
        Unguarded (its step never diverges: no halving).

    Returns
    -------
    status : int
        OK, SINGULAR or NOT_FINITE.
    done : int
        The steps completed.
    at_rest : bool
        Whether no step solved anything.
    """
    n2 = y.shape[0]
    n = n2 // 2
    before = y.copy()
    work = rosenbrock_workspace(n, scene, layout, startup.m.shape[0])
    status, solved = rosenbrock_piece(y, h, startup, drag, scene, layout, work)
    if status == OK and not finite(y):
        status = NOT_FINITE
    if status != OK:
        return status, 0, not solved
    if steps == 1:
        return OK, 1, not solved
    linear = work.linear
    rate, difference, weighted, stage = np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2)
    tau = 2.0 * h / 3.0
    for step in range(1, steps):
        weighted_rate(y, drag, scene, linear.f, rate)
        spring_blocks(y[:n], y[n:], scene, linear.K, linear.D)
        assemble(linear.K, linear.D, tau, scene, layout, linear.storage[0])
        if factor(linear.storage[0], layout, linear.pivots[0], scene) != OK:
            return SINGULAR, step, not solved
        for k in range(n2):
            difference[k] = (y[k] - before[k]) / (2.0 * h)
        weight_into(difference, scene.mass, weighted)
        for k in range(n2):
            weighted[k] = rate[k] + weighted[k]
        if stage_solve(weighted, tau, linear.storage[0], linear.pivots[0], scene, layout, linear, stage):
            solved = True
        for k in range(n2):
            before[k] = y[k]
            y[k] = y[k] + tau * stage[k]
        if not finite(y):
            return NOT_FINITE, step, not solved
    return OK, steps, not solved

"""Rosenbrock methods (linearized implicit Euler, SDIRK2, the trapezoidal rule, RODAS4): one step.

The compiled twin of :class:`integrator.methods.rosenbrock.RosenbrockMethod`, the tableau given as
:class:`RosenbrockCoefficients`. A fixed step (:func:`rosenbrock_piece`) and an adaptive one
(:func:`rosenbrock_attempt`); :mod:`.drivers` runs them over an interval.
"""

from typing import NamedTuple

import numpy as np

from .control import STEP_SHRINK_MAX, pi_decision, scaled_error
from .data import CG_CORRECTION, CG_LOCAL_ERROR, DIVERGED, OK, SINGULAR
from .forces import add_forces, add_multiple, assemble, spring_blocks, weight_into, weighted_rate
from .factorizations import factor
from .guard import physical
from .linear_implicit import Linearization, linearization, stage_solve


class RosenbrockWork(NamedTuple):
    """Work space of Rosenbrock steps (``s`` stages, ``2 ndof`` entries a state).

    Attributes
    ----------
    linear : Linearization
        One factorization.
    U : ndarray, shape (s, 2 ndof)
        The stages.
    rate, point, rhs, coupling, weighted : ndarray, shape (2 ndof,)
        A stage's rate, its point, its right-hand side, the coupling to earlier stages.
    y1, estimate, filtered : ndarray, shape (2 ndof,)
        The new state and the error estimate (filtered: passed through the matrix once more).
    """

    linear: Linearization
    U: np.ndarray
    rate: np.ndarray
    point: np.ndarray
    rhs: np.ndarray
    coupling: np.ndarray
    weighted: np.ndarray
    y1: np.ndarray
    estimate: np.ndarray
    filtered: np.ndarray


def rosenbrock_workspace(ndof, scene, layout, stages):
    """The work space of Rosenbrock steps with ``stages`` stages."""
    n2 = 2 * ndof
    return RosenbrockWork(linearization(ndof, scene, layout, 1), np.empty((stages, n2)), np.empty(n2),
                          np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2),
                          np.empty(n2))


def rosenbrock_stages(y, h, stages, tableau, drag, scene, layout, work):
    """The first ``stages`` stages ``work.U`` of a step of ``h`` from ``y`` (shape (2 ndof,)).

    The spring blocks and the factorization of ``gamma h`` must be in ``work.linear`` (row 0).
    Returns whether any stage solved something (else the step was at rest).
    """
    n2 = y.shape[0]
    a, c, U, new_rate, coupled = tableau.a, tableau.c, work.U, tableau.new_rate, tableau.coupled
    rate, point, rhs, coupling, weighted = work.rate, work.point, work.rhs, work.coupling, work.weighted
    storage, pivots = work.linear.storage[0], work.linear.pivots[0]
    tau = tableau.gamma * h
    solved = False
    weighted_rate(y, drag, scene, work.linear.f, rate)
    # (the sums over earlier stages run stage by stage, each a streaming loop over the state
    # that vectorizes, in the same order of additions as stage-innermost loops would)
    for i in range(stages):
        if i > 0 and new_rate[i]:
            point[:] = y
            for j in range(i):
                add_multiple(a[i, j], U[j], point)
            weighted_rate(point, drag, scene, work.linear.f, rate)
        if coupled[i]:
            coupling[:] = 0.0
            for j in range(i):
                add_multiple(c[i, j], U[j], coupling)
            for k in range(n2):
                coupling[k] /= h
            weight_into(coupling, scene.mass, weighted)
            for k in range(n2):
                rhs[k] = tau * (rate[k] + weighted[k])
        else:
            for k in range(n2):
                rhs[k] = tau * rate[k]
        if stage_solve(rhs, tau, storage, pivots, scene, layout, work.linear, U[i]):
            solved = True
    return solved


def rosenbrock_piece(y, h, tableau, drag, scene, layout, work):
    """One fixed step of ``h`` from ``y`` (shape (2 ndof,)), in place when it succeeds.

    Only the solution stages are taken. With ``tableau.guard`` a step whose
    estimate (over those stages) exceeds ``guard_limit (1 + |y0|)`` is refused
    (:data:`DIVERGED`, ``y`` untouched), for the driver to halve:
    ``RosenbrockMethod._guarded``.

    Returns
    -------
    status : int
        OK, DIVERGED or SINGULAR.
    solved : bool
        Whether any stage solved something.
    """
    n2 = y.shape[0]
    n = n2 // 2
    stages = tableau.m.shape[0]
    m, e, U, y1, linear = tableau.m, tableau.e, work.U, work.y1, work.linear
    spring_blocks(y[:n], y[n:], scene, linear.K, linear.D)
    assemble(linear.K, linear.D, tableau.gamma * h, scene, layout, linear.storage[0])
    if factor(linear.storage[0], layout, linear.pivots[0], scene) != OK:
        return SINGULAR, False
    solved = rosenbrock_stages(y, h, stages, tableau, drag, scene, layout, work)
    y1[:] = y
    for i in range(stages):
        add_multiple(m[i], U[i], y1)
    if tableau.guard:
        estimate = work.estimate
        estimate[:] = 0.0
        for i in range(stages):
            add_multiple(e[i], U[i], estimate)
        size = 0.0
        for k in range(n2):
            size = max(size, abs(estimate[k]) / (1.0 + abs(y[k])))
        if not (size <= tableau.guard_limit):  # (a NaN estimate counts as too large)
            return DIVERGED, solved
    for k in range(n2):
        y[k] = y1[k]
    return OK, solved


def implicit_euler_correction(y0, y, h, drag, scene, layout, work):
    """One Newton iteration of implicit Euler's equations ``x1 = x0 + h v1``, ``M (v1 - v0) = h f(x1, v1)``
    from ``y0``'s step of ``h`` to ``y`` (which the guard refused), linearized at ``y``, in place on ``y``:
    OK or SINGULAR. The numpy twin: ``LinearizedImplicitEuler.corrected``.

    The Newton system ``(M - h df/dv - h^2 df/dx) ddv = -R2 - h df/dx R1`` with ``R1 = x1 - x0 - h v1``
    and ``R2 = M (v1 - v0) - h f(x1, v1)`` is a stage solve of ``W = (-R1, -R2)``; its CG solve is a
    correction's (:data:`CG_CORRECTION`) where the interval's solves are only as exact as the step.
    """
    n = y.shape[0] // 2
    linear, W, K = work.linear, work.estimate, work.y1
    spring_blocks(y[:n], y[n:], scene, linear.K, linear.D)
    assemble(linear.K, linear.D, h, scene, layout, linear.storage[0])
    if factor(linear.storage[0], layout, linear.pivots[0], scene) != OK:
        return SINGULAR
    add_forces(y[:n], y[n:], drag, scene, linear.f)
    mass = scene.mass
    for k in range(n):
        W[k] = y0[k] + h * y[n + k] - y[k]
        W[n + k] = h * linear.f[k] - mass[k] * (y[n + k] - y0[n + k])
    memory = scene.cg_memory
    local_error = memory[CG_LOCAL_ERROR]
    if local_error > 0.0:  # (where the solves are only as exact as the step; else to rtol, as all of them)
        memory[CG_LOCAL_ERROR] = CG_CORRECTION
    stage_solve(W, h, linear.storage[0], linear.pivots[0], scene, layout, linear, K)
    memory[CG_LOCAL_ERROR] = local_error
    for k in range(2 * n):
        y[k] += K[k]
    return OK


def rosenbrock_attempt(y, trial, error, after_rejection, tolerance, tableau, drag, scene, layout, work):
    """An adaptive step of ``trial`` from ``y`` (shape (2 ndof,)): an attempt of :func:`.drivers.adaptive_interval`.

    Every stage is taken; the estimate, filtered when the tableau asks, is
    judged by the PI controller (:func:`.control.pi_decision`), whose memory
    ``error`` is. A singular matrix, or a new state that is not physical
    (:func:`.guard.physical`), rejects the step with the largest shrink.
    """
    n2 = y.shape[0]
    n = n2 // 2
    stages, solution_stages = tableau.a.shape[0], tableau.m.shape[0]
    m, e, U, y1, estimate, linear = tableau.m, tableau.e, work.U, work.y1, work.estimate, work.linear
    spring_blocks(y[:n], y[n:], scene, linear.K, linear.D)
    assemble(linear.K, linear.D, tableau.gamma * trial, scene, layout, linear.storage[0])
    if factor(linear.storage[0], layout, linear.pivots[0], scene) != OK:
        return False, trial * STEP_SHRINK_MAX, error, 0
    rosenbrock_stages(y, trial, stages, tableau, drag, scene, layout, work)
    y1[:] = y
    for i in range(solution_stages):
        add_multiple(m[i], U[i], y1)
    estimate[:] = 0.0
    for i in range(stages):
        add_multiple(e[i], U[i], estimate)
    if not physical(y, y1, trial, drag, scene, True):
        return False, trial * STEP_SHRINK_MAX, error, 0
    if tableau.filter_error:
        weight_into(estimate, scene.mass, work.weighted)
        stage_solve(work.weighted, tableau.gamma * trial, linear.storage[0], linear.pivots[0], scene, layout, linear,
                    work.filtered)
        err = scaled_error(work.filtered, y, y1, tolerance)
    else:
        err = scaled_error(estimate, y, y1, tolerance)
    accept, proposed, error = pi_decision(err, trial, error, after_rejection, tableau.error_order)
    if accept:
        for k in range(n2):
            y[k] = y1[k]
    return accept, proposed, error, 0

"""ESDIRK methods with Newton-solved stages (ESDIRK4): one step.

The compiled twin of :class:`integrator.methods.esdirk.EsdirkMethod`, iteration for iteration:
each iteration of a stage but the first evaluates the spring blocks at the current iterate,
assembles and factorizes ``I - gamma h J`` and solves once; the first iteration of a stage keeps
the last factorization and evaluates the rate at the stage's start (the last stage's value). A
fixed step (:func:`esdirk_piece`) and an adaptive one (:func:`esdirk_attempt`); :mod:`.drivers`
runs them over an interval.
"""

import math
from typing import NamedTuple

import numpy as np

from .control import STEP_SHRINK_MAX, finite, pi_decision, scaled_error
from .data import DIVERGED, OK, SINGULAR
from .factorizations import factor
from .forces import assemble, spring_blocks, unweighted_rate, weight_into, weighted_rate
from .guard import physical
from .linear_implicit import Linearization, linearization, stage_solve


class EsdirkWork(NamedTuple):
    """Work space of ESDIRK steps (``s`` stages, ``2 ndof`` entries a state).

    Attributes
    ----------
    linear : Linearization
        The factorization of the last iterate.
    stages : ndarray, shape (s, 2 ndof)
        The stage rates ``F_i`` (unweighted).
    Y, base, rate, rhs, correction, estimate, filtered : ndarray, shape (2 ndof,)
        The iterate, the stage's explicit part, the weighted rate, a Newton right-hand side and
        correction, the error estimate (weighted, then filtered).
    """

    linear: Linearization
    stages: np.ndarray
    Y: np.ndarray
    base: np.ndarray
    rate: np.ndarray
    rhs: np.ndarray
    correction: np.ndarray
    estimate: np.ndarray
    filtered: np.ndarray


def esdirk_workspace(ndof, scene, layout, stages):
    n2 = 2 * ndof
    return EsdirkWork(linearization(ndof, scene, layout, 1), np.empty((stages, n2)), np.empty(n2), np.empty(n2),
                      np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2))


#: A contraction at most this fast (the last correction over the one before) is trusted to go on.
CONTRACTION_TRUSTED = 0.1


def converged_by_contraction(size, previous, tolerance):
    """Whether an iteration contracting from ``previous`` to ``size`` is within ``tolerance`` of its limit.

    What a contraction of rate ``theta`` has left to correct is at most
    ``theta / (1 - theta) size`` (Hairer and Wanner IV.8, (8.10)); trusted
    only for a clear contraction, :data:`CONTRACTION_TRUSTED`. Newton's
    quadratic convergence makes it stop a correction earlier than ``size <=
    tolerance``: 13% fewer iterations on the swung hanging chain, the same states.
    """
    theta = size / previous
    return theta <= CONTRACTION_TRUSTED and theta / (1.0 - theta) * size <= tolerance


def _relinearize(x, v, tau, scene, layout, linear):
    """The spring blocks at ``(x, v)`` and ``I - tau J`` factorized there; whether the factorization succeeded."""
    spring_blocks(x, v, scene, linear.K, linear.D)
    assemble(linear.K, linear.D, tau, scene, layout, linear.storage[0])
    return factor(linear.storage[0], layout, linear.pivots[0], scene) == OK


def esdirk_stages(y, h, tableau, newton_tolerance, drag, scene, layout, work):
    """The stages of a step of ``h`` from ``y``, solved by Newton's method; ``work.Y`` holds the new state.

    Returns ``(status, solved)``: OK, DIVERGED (an iteration diverged or did not converge) or
    SINGULAR; whether the last solve solved anything.
    """
    n2 = y.shape[0]
    n = n2 // 2
    A, linear = tableau.a, work.linear
    stages, Y, base, rate, rhs, correction = work.stages, work.Y, work.base, work.rate, work.rhs, work.correction
    tau = tableau.gamma * h
    if not _relinearize(y[:n], y[n:], tau, scene, layout, linear):
        return SINGULAR, False
    unweighted_rate(y, drag, scene, linear.f, stages[0])
    for k in range(n2):
        Y[k] = y[k]
    solved = False
    for i in range(1, A.shape[0]):
        for k in range(n2):
            total = 0.0
            for j in range(i):
                total += A[i, j] * stages[j, k]
            base[k] = y[k] + h * total
        previous = 0.0
        converged = False
        for iteration in range(tableau.max_iterations):
            if iteration > 0 and not _relinearize(Y[:n], Y[n:], tau, scene, layout, linear):
                return SINGULAR, solved
            weighted_rate(Y, drag, scene, linear.f, rate)
            for k in range(n2):
                rhs[k] = base[k] - Y[k]
            weight_into(rhs, scene.mass, correction)
            for k in range(n2):
                rhs[k] = correction[k] + tau * rate[k]
            solved = stage_solve(rhs, tau, linear.storage[0], linear.pivots[0], scene, layout, linear, correction)
            size = 0.0
            for k in range(n2):
                Y[k] += correction[k]
                size = max(size, abs(correction[k]) / (1.0 + abs(Y[k])))
            if not math.isfinite(size) or (iteration >= 2 and size > tableau.divergence * previous):
                return DIVERGED, solved
            if size <= newton_tolerance or (iteration >= 1 and converged_by_contraction(size, previous,
                                                                                         newton_tolerance)):
                converged = True
                break
            previous = size
        if not converged:
            return DIVERGED, solved
        for k in range(n2):
            stages[i, k] = (Y[k] - base[k]) / tau
    return OK, solved


def esdirk_piece(y, h, tableau, drag, scene, layout, work):
    """One fixed step of ``h`` from ``y`` (shape (2 ndof,)), in place when it succeeds: ``(status, solved)``."""
    status, solved = esdirk_stages(y, h, tableau, tableau.fixed_tolerance, drag, scene, layout, work)
    if status == OK:
        for k in range(y.shape[0]):
            y[k] = work.Y[k]
    return status, solved


def esdirk_attempt(y, trial, error, after_rejection, tolerance, tableau, drag, scene, layout, work):
    """An adaptive step of ``trial`` from ``y``: an attempt of :func:`.drivers.adaptive_interval`.

    A Newton failure, or a state that is not finite or not physical (:mod:`.guard`), rejects the
    step with the largest shrink; else the estimate, filtered through ``(I - gamma h J)^-1``, is
    judged by the PI controller.
    """
    n2 = y.shape[0]
    status, _ = esdirk_stages(y, trial, tableau, tableau.newton_fraction * tolerance, drag, scene, layout, work)
    Y = work.Y
    if status != OK or not finite(Y) or not physical(y, Y, trial, drag, scene, False):
        return False, trial * STEP_SHRINK_MAX, error, 0
    e, stages, estimate, linear = tableau.e, work.stages, work.estimate, work.linear
    for k in range(n2):
        total = 0.0
        for i in range(e.shape[0]):
            total += e[i] * stages[i, k]
        work.rhs[k] = trial * total
    weight_into(work.rhs, scene.mass, estimate)
    stage_solve(estimate, tableau.gamma * trial, linear.storage[0], linear.pivots[0], scene, layout, linear,
                work.filtered)
    accept, proposed, error = pi_decision(scaled_error(work.filtered, y, Y, tolerance), trial, error, after_rejection,
                                          tableau.error_order)
    if accept:
        for k in range(n2):
            y[k] = Y[k]
    return accept, proposed, error, 0

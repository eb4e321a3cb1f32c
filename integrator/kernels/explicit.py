"""Explicit methods: explicit and symplectic Euler over an interval, explicit Runge-Kutta steps.

The compiled twins of :mod:`integrator.methods.explicit` and
:class:`integrator.methods.runge_kutta.ExplicitRungeKutta`; the adaptive Runge-Kutta step
(:func:`explicit_rk_attempt`) runs in :mod:`.drivers`. No linear solve: a state's rate is
``(v, M^-1 f)``, pinned dofs at rest.
"""

from typing import NamedTuple

import numpy as np

from .control import finite, pi_decision, scaled_error
from .data import NOT_FINITE, OK
from .forces import add_forces, unweighted_rate


def explicit_fixed(y, steps, h, drag, scene, symplectic):
    """``steps`` steps of ``h`` of explicit (``x += h v0``, ``v += h a0``) or, with ``symplectic``,
    symplectic Euler (``v += h a0``, ``x += h v1``), ``y`` (shape (2 ndof,)) in place.

    Returns ``(status, steps done)``, the status OK or NOT_FINITE.
    """
    n2 = y.shape[0]
    n = n2 // 2
    mass, free_index = scene.mass, scene.free_index
    f = np.empty(n)
    for step in range(steps):
        add_forces(y[:n], y[n:], drag, scene, f)
        for k in range(n):
            dv = f[k] / mass[k] * h if free_index[k] >= 0 else 0.0
            if symplectic:
                y[n + k] += dv
                y[k] += h * y[n + k]
            else:
                y[k] += h * y[n + k]
                y[n + k] += dv
        if not finite(y):
            return NOT_FINITE, step
    return OK, steps


class ButcherWork(NamedTuple):
    """Work space of explicit Runge-Kutta steps (``s`` stages, ``2 ndof`` entries a state).

    Attributes
    ----------
    stages : ndarray, shape (s, 2 ndof)
        The stage rates; row 0 holds the rate at the current state between steps.
    f : ndarray, shape (ndof,)
    point, y1, estimate : ndarray, shape (2 ndof,)
        A stage's point, the new state, the error estimate.
    fsal : bool
        The tableau's last stage is the next step's first (:func:`first_same_as_last`).
    """

    stages: np.ndarray
    f: np.ndarray
    point: np.ndarray
    y1: np.ndarray
    estimate: np.ndarray
    fsal: bool


def explicit_rk_workspace(y, drag, scene, tableau):
    """The work space of Runge-Kutta steps from ``y`` (shape (2 ndof,)), with the rate at ``y`` in ``stages[0]``."""
    n2 = y.shape[0]
    work = ButcherWork(np.empty((tableau.b.shape[0], n2)), np.empty(n2 // 2), np.empty(n2), np.empty(n2),
                       np.empty(n2), first_same_as_last(tableau.a, tableau.b))
    unweighted_rate(y, drag, scene, work.f, work.stages[0])
    return work


def first_same_as_last(a, b):
    """Whether the tableau's last stage is taken at the new point: the last row of ``a`` (shape (s, s)) is ``b``
    (shape (s,)) and ``b_s = 0``."""
    count = b.shape[0]
    if b[count - 1] != 0.0:
        return False
    for j in range(count - 1):
        if a[count - 1, j] != b[j]:
            return False
    return True


def next_first_stage(y, drag, scene, work):
    """``stages[0] = f(y)`` at the accepted new point: the last stage itself when the tableau is FSAL.

    Its point was summed in the same order as ``y`` (``b_s = 0`` adds nothing),
    so it is bit for bit the same state, and one force evaluation per step is saved.
    """
    stages = work.stages
    if work.fsal:
        last = stages.shape[0] - 1
        for k in range(y.shape[0]):
            stages[0, k] = stages[last, k]
    else:
        unweighted_rate(y, drag, scene, work.f, stages[0])


def explicit_rk_step(y, h, drag, scene, tableau, work):
    """One explicit Runge-Kutta step of ``h`` from ``y`` (shape (2 ndof,)) into ``work.y1``.

    ``work.stages[0]`` must hold ``f(y)``.
    """
    n2 = y.shape[0]
    a, b, stages, point, y1 = tableau.a, tableau.b, work.stages, work.point, work.y1
    count = b.shape[0]
    for i in range(1, count):
        for k in range(n2):
            total = 0.0
            for j in range(i):
                total += a[i, j] * stages[j, k]
            point[k] = y[k] + h * total
        unweighted_rate(point, drag, scene, work.f, stages[i])
    for k in range(n2):
        total = 0.0
        for i in range(count):
            total += b[i] * stages[i, k]
        y1[k] = y[k] + h * total


def explicit_rk_fixed(y, steps, h, drag, scene, tableau):
    """``steps`` explicit Runge-Kutta steps of ``h``, ``y`` (shape (2 ndof,)) in place; ``(status, steps done)``."""
    n2 = y.shape[0]
    work = explicit_rk_workspace(y, drag, scene, tableau)
    y1 = work.y1
    for step in range(steps):
        explicit_rk_step(y, h, drag, scene, tableau, work)
        for k in range(n2):
            y[k] = y1[k]
        if not finite(y):
            return NOT_FINITE, step
        next_first_stage(y, drag, scene, work)
    return OK, steps


def explicit_rk_attempt(y, trial, error, after_rejection, tolerance, tableau, drag, scene, work):
    """An adaptive Runge-Kutta step of ``trial`` from ``y`` (shape (2 ndof,)): an attempt of
    :func:`.drivers.adaptive_interval`.

    Its embedded estimate is judged by the PI controller, whose memory ``error``
    is; an accepted step leaves the rate at the new state in ``work.stages[0]``.
    """
    n2 = y.shape[0]
    e, stages, estimate, y1 = tableau.e, work.stages, work.estimate, work.y1
    explicit_rk_step(y, trial, drag, scene, tableau, work)
    for k in range(n2):
        total = 0.0
        for i in range(e.shape[0]):
            total += e[i] * stages[i, k]
        estimate[k] = trial * total
    accept, proposed, error = pi_decision(scaled_error(estimate, y, y1, tolerance), trial, error, after_rejection,
                                          tableau.error_order)
    if accept:
        for k in range(n2):
            y[k] = y1[k]
        next_first_stage(y, drag, scene, work)
    return accept, proposed, error, 0

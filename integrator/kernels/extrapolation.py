"""The extrapolated linearly implicit Euler: a fixed macro step and an adaptive one with SEULEX's
order and step control.

The compiled twin of :class:`integrator.methods.extrapolation.ExtrapolatedEuler` and its
``ExtrapolationController``, decision for decision; :mod:`.drivers` runs the steps over an interval.
Row ``j`` of the table takes ``j`` substeps (the harmonic sequence) with the Jacobian frozen at the
macro step's start, one factorization per row.
"""

import math
from typing import NamedTuple

import numpy as np

from .control import STEP_SHRINK_MAX, scaled_error
from .data import DIVERGED, OK, SINGULAR
from .factorizations import factor
from .forces import assemble, spring_blocks, weight_into, weighted_rate
from .guard import physical
from .linear_implicit import Linearization, linearization, stage_solve

#: ExtrapolationController's safety factor and bounds of a column's step change.
SAFETY, SHRINK_MAX, GROWTH_MAX = 0.9, 0.2, 4.0
#: One column lower when its work per time is below this fraction of the chosen column's ...
LOWER_COLUMN_GAIN = 0.8
#: ... one higher when the chosen column's is below this fraction of the one below.
HIGHER_COLUMN_GAIN = 0.9


class ExtrapolationWork(NamedTuple):
    """Work space of macro steps with up to ``rows`` rows (``2 ndof`` entries a state).

    Attributes
    ----------
    rate0, rate : ndarray, shape (2 ndof,)
        The weighted rate at the macro step's start, and at a substep.
    previous, current : ndarray, shape (rows, 2 ndof)
        Two rows of the Aitken-Neville table.
    delta, first, correction, weighted, scale, estimate : ndarray, shape (2 ndof,)
        A substep's increment, the first substep's, the stability check's correction, a
        weighted increment, the scale ``1 + |y0|``, a column's error estimate.
    errors : ndarray, shape (rows,)
        The scaled estimates of columns 2, 3, ...
    steps, per_time : ndarray, shape (rows + 1,)
        Each column's proposed step and its work per time.
    linear : Linearization
        One factorization per row.
    """

    rate0: np.ndarray
    rate: np.ndarray
    previous: np.ndarray
    current: np.ndarray
    delta: np.ndarray
    first: np.ndarray
    correction: np.ndarray
    weighted: np.ndarray
    scale: np.ndarray
    estimate: np.ndarray
    errors: np.ndarray
    steps: np.ndarray
    per_time: np.ndarray
    linear: Linearization


def extrapolation_workspace(ndof, scene, layout, rows):
    """The work space of macro steps with up to ``rows`` rows."""
    n2 = 2 * ndof
    return ExtrapolationWork(np.empty(n2), np.empty(n2), np.empty((rows, n2)), np.empty((rows, n2)), np.empty(n2),
                             np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(rows),
                             np.empty(rows + 1), np.empty(rows + 1), linearization(ndof, scene, layout, rows))


def start_macro_step(y, drag, scene, work):
    """The rate, the spring blocks and the scale ``1 + |y|`` at the macro step's start ``y`` (shape (2 ndof,))."""
    n = y.shape[0] // 2
    scale = work.scale
    weighted_rate(y, drag, scene, work.linear.f, work.rate0)
    spring_blocks(y[:n], y[n:], scene, work.linear.K, work.linear.D)
    for k in range(y.shape[0]):
        scale[k] = 1.0 + abs(y[k])


def extrapolation_row(j, y0, H, drag, scene, layout, work, y):
    """``T_j1`` into ``y``: ``j`` linearly implicit Euler substeps of ``H / j`` from ``y0``; returns a status.

    Factorizes ``(M - tau D - tau^2 K)`` for ``tau = H / j`` into row ``j - 1``. On
    row 2 the simplified-Newton correction of the first substep must not exceed it
    (in ``work.scale``): else DIVERGED (the frozen Jacobian fails; SEULEX's check).

    Parameters
    ----------
    y0, y : ndarray, shape (2 ndof,)
    """
    n2 = y0.shape[0]
    row = j - 1
    linear, delta, first, weighted, correction = work.linear, work.delta, work.first, work.weighted, work.correction
    rate0, rate, scale = work.rate0, work.rate, work.scale
    dt = H / j
    storage, pivots = linear.storage[row], linear.pivots[row]
    assemble(linear.K, linear.D, dt, scene, layout, storage)
    if factor(storage, layout, pivots, scene) != OK:
        return SINGULAR
    for k in range(n2):
        y[k] = y0[k]
    for i in range(j):
        if i:
            weighted_rate(y, drag, scene, linear.f, rate)
            for k in range(n2):
                weighted[k] = dt * rate[k]
        else:
            for k in range(n2):
                weighted[k] = dt * rate0[k]
        stage_solve(weighted, dt, storage, pivots, scene, layout, linear, delta)
        if i == 0:
            for k in range(n2):
                first[k] = delta[k]
        elif i == 1 and j == 2:
            weight_into(first, scene.mass, weighted)
            stage_solve(weighted, dt, storage, pivots, scene, layout, linear, correction)
            size = 0.0
            corrected = 0.0
            for k in range(n2):
                size = max(size, abs(first[k]) / scale[k])
                corrected = max(corrected, abs(delta[k] - correction[k]) / scale[k])
            if size > 0.0 and corrected > size:
                return DIVERGED
        for k in range(n2):
            y[k] += delta[k]
    return OK


def extrapolate_row(previous, current, j):
    """Aitken-Neville in h: ``current[l] = current[l-1] + (current[l-1] - previous[l-1]) n_{j-l} / (n_j - n_{j-l})``
    for ``l = 1..j-1``; ``current[0]`` holds ``T_j1`` (harmonic sequence ``n_j = j``).

    Parameters
    ----------
    previous, current : ndarray, shape (rows, 2 ndof)
        Rows ``j - 1`` and ``j`` of the table.
    """
    n2 = current.shape[1]
    for column in range(1, j):
        lower = j - column
        for k in range(n2):
            current[column, k] = (current[column - 1, k]
                                  + (current[column - 1, k] - previous[column - 1, k]) * lower / (j - lower))


def extrapolation_piece(y, H, order, drag, scene, layout, work):
    """One fixed-order macro step ``T_KK`` of ``H`` from ``y`` (shape (2 ndof,)), in place when it succeeds.

    Returns a status: DIVERGED (``y`` untouched) when the stability check fails
    or the table's last correction exceeds the step's whole change, as the numpy
    version; SINGULAR when a row's matrix is.
    """
    n2 = y.shape[0]
    previous, current, scale = work.previous, work.current, work.scale
    start_macro_step(y, drag, scene, work)
    for j in range(1, order + 1):
        status = extrapolation_row(j, y, H, drag, scene, layout, work, current[0])
        if status != OK:
            return status
        extrapolate_row(previous, current, j)
        previous, current = current, previous
    if order >= 2:
        size_correction = 0.0
        size_change = 0.0
        for k in range(n2):
            size_correction = max(size_correction, abs(previous[order - 1, k] - previous[order - 2, k]) / scale[k])
            size_change = max(size_change, abs(previous[order - 1, k] - y[k]) / scale[k])
        if not (math.isfinite(size_correction) and math.isfinite(size_change) and size_correction <= size_change):
            return DIVERGED
    for k in range(n2):
        y[k] = previous[order - 1, k]
    return OK


def extrapolation_work(column, settings):
    """``A_c``: the work of rows 1..c of a macro step (``ExtrapolationController.work``)."""
    total = settings.jacobian_work
    for j in range(1, column + 1):
        total += settings.factorization_work + j * settings.substep_work
    return total


def extrapolation_attempt(y, trial, order, after_rejection, tolerance, settings, drag, scene, layout, work):
    """An adaptive macro step of ``trial`` from ``y`` (shape (2 ndof,)) at the proposed column ``order``: an
    attempt of :func:`.drivers.adaptive_interval`.

    Rows until a column's estimate meets the tolerance, as ``ExtrapolatedEuler._adaptive``
    (with its convergence monitor), then :func:`extrapolation_decision`.
    """
    n2 = y.shape[0]
    previous, current, estimate, errors = work.previous, work.current, work.estimate, work.errors
    target = settings.first_column if order == 0 else order
    target = max(2, min(settings.max_order, target))
    start_macro_step(y, drag, scene, work)
    last_row = min(target + 1, settings.max_order)
    count = 0          # estimates so far (columns 2..)
    column = 0         # accepted column, 0: rejected
    unstable = False
    singular = False
    for j in range(1, last_row + 1):
        status = extrapolation_row(j, y, trial, drag, scene, layout, work, current[0])
        if status == DIVERGED:
            unstable = True
            break
        if status != OK:
            singular = True
            break
        extrapolate_row(previous, current, j)
        previous, current = current, previous
        if j < 2:
            continue
        for k in range(n2):
            estimate[k] = previous[j - 1, k] - previous[j - 2, k]
        err = scaled_error(estimate, y, previous[j - 1], tolerance)
        errors[count] = err
        count += 1
        if j < target - 1:
            continue
        if err <= 1.0:
            column = j
            break
        # convergence monitor: the estimate falls by about n_{j+1} per column, so an
        # estimate this far above the tolerance will not converge by the last row
        if j == target - 1 and err > target * (target + 1):
            break
        if j == target and err > target + 1:
            break
    if singular:
        return False, trial * STEP_SHRINK_MAX, 0.0, order
    if unstable or count == 0:
        return False, 0.5 * trial, 0.0, target
    accept = column > 0
    if accept and not physical(y, previous[column - 1], trial, drag, scene, True):
        return False, trial * STEP_SHRINK_MAX, 0.0, order
    proposed, order = extrapolation_decision(trial, target, column, count, after_rejection, settings, work)
    if accept:
        for k in range(n2):
            y[k] = previous[column - 1, k]
    return accept, proposed, 0.0, order


def extrapolation_decision(trial, target, column, count, after_rejection, settings, work):
    """``ExtrapolationController.decide`` on a macro step whose ``count`` estimates are in ``work.errors``.

    ``column`` is the accepted column (0: rejected). Each column's step follows from
    its estimate; the column of least work per time is kept, one lower or (after an
    acceptance, not after a rejection) one higher. Returns ``(proposed step, column)``.
    """
    errors, steps, per_time = work.errors, work.steps, work.per_time
    for index in range(count):
        c = index + 2
        e = errors[index]
        if e == 0.0:
            factor_ = GROWTH_MAX
        elif not math.isfinite(e):
            factor_ = SHRINK_MAX
        else:
            factor_ = min(GROWTH_MAX, max(SHRINK_MAX, SAFETY * e ** (-1.0 / c)))
        steps[c] = trial * factor_
        per_time[c] = extrapolation_work(c, settings) / steps[c]
    highest = count + 1
    accept = column > 0
    chosen = column if accept else min(target, highest)
    if chosen - 1 >= 2 and per_time[chosen - 1] < LOWER_COLUMN_GAIN * per_time[chosen]:
        chosen -= 1
    elif (accept and not after_rejection and chosen + 1 <= settings.max_order
          and (chosen - 1 < 2 or per_time[chosen] < HIGHER_COLUMN_GAIN * per_time[chosen - 1])):
        return (steps[chosen] * extrapolation_work(chosen + 1, settings) / extrapolation_work(chosen, settings),
                chosen + 1)
    step = steps[chosen]
    if after_rejection or not accept:
        step = min(step, trial)
        chosen = min(chosen, target)
    return step, max(2, chosen)

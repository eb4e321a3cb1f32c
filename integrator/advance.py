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
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .closed_form import advance_closed_form, advance_linear_coupled
from .errors import StepFailure

#: How far above a whole number H / h may be and still count as it, in substeps
#: (far above the division's round-off, ~1e-16 H / h, up to H / h ~ 1e9).
SUBSTEP_SLACK = 1e-6
#: Most substeps one interval may take one by one (the closed-form path has no
#: limit: its cost does not grow with the count). Beyond this a tiny ``h`` would
#: keep the caller (an FMU inside a co-simulation) busy for minutes or hours.
MAX_STEPWISE_SUBSTEPS = 10_000_000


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
    slack = max(SUBSTEP_SLACK, 4e-16 * ratio)  # the division's round-off for huge ratios
    return max(1, math.ceil(ratio - slack))


class AdvanceResult(NamedTuple):
    """A state after an interval, with the work it took and the path that ran.

    ``path`` is ``"closed_form"`` (decoupled linear dynamics: all substeps as
    one affine map), ``"lti_power"`` (a small coupled linear scene: the same
    with a dense matrix power) or, stepping substep by substep, the linear-solve path of
    the last substep (:class:`~integrator.steppers.StepStats`: ``"explicit"``,
    ``"dense"``, ``"sparse_lu"``, ``"cg"``, ``"factorized_once"``).
    """

    state: object
    substeps: int
    linear_iterations: int
    newton_iterations: int
    path: str = "explicit"


def is_finite_state(state) -> bool:
    if isinstance(state, np.ndarray):
        return bool(np.all(np.isfinite(state)))
    return state.is_finite()


def advance(dynamics, state, stepper, H: float, h: float, *, closed_form: bool = True) -> AdvanceResult:
    """Advance ``state`` of ``dynamics`` over ``H`` with substeps of at most ``h``.

    When the dynamics are decoupled and linear (``decoupled_modes``) and the
    stepper offers its per-step affine map, the ``n`` substeps are applied at
    once (:mod:`integrator.closed_form`): same result up to round-off, cost
    independent of ``n``. ``closed_form=False`` forces the stepwise path.

    Parameters
    ----------
    dynamics : first- or second-order dynamics (input held fixed)
    state : ndarray, shape (n,) for first order, or SecondOrderState
    stepper : Stepper
    H, h : float
        Interval and maximum internal step, s.

    Raises
    ------
    StepFailure
        If a substep fails (linear or Newton solve) or produces a non-finite
        state. ``state`` itself is untouched, so the caller keeps the last good
        state.
    """
    n = substep_count(H, h)
    dt = H / n
    if closed_form:
        jumped = advance_closed_form(dynamics, state, stepper, dt, n)
        path = "closed_form"
        if jumped is None:
            jumped = advance_linear_coupled(dynamics, state, stepper, dt, n)
            path = "lti_power"
        if jumped is False:
            raise StepFailure(f"{stepper.name} produced a non-finite state within {n} substeps of {dt:g} s")
        if jumped is not None:
            return AdvanceResult(jumped, n, 0, 0, path)
    if n > MAX_STEPWISE_SUBSTEPS:
        raise StepFailure(
            f"the interval {H:g} s with the step h = {h:g} s needs {n} substeps, more than the "
            f"{MAX_STEPWISE_SUBSTEPS} this scene may take one by one; raise `h` or shorten the interval"
        )
    linear_iterations = newton_iterations = 0
    path = "explicit"
    current = state
    for substep in range(n):
        try:
            # An exploding explicit run overflows; that is detected and
            # reported below, so numpy's own overflow warnings are only noise.
            with np.errstate(over="ignore", invalid="ignore"):
                current, stats = stepper.step(dynamics, current, dt)
        except StepFailure as failure:
            raise StepFailure(
                f"substep {substep + 1} of {n}: {failure.message}",
                linear_iterations=linear_iterations + failure.linear_iterations,
                newton_iterations=newton_iterations + failure.newton_iterations,
            ) from None
        linear_iterations += stats.linear_iterations
        newton_iterations += stats.newton_iterations
        path = stats.solver
        if not is_finite_state(current):
            raise StepFailure(
                f"{stepper.name} produced a non-finite state at substep {substep + 1} of {n} (step {dt:g} s)",
                linear_iterations=linear_iterations,
                newton_iterations=newton_iterations,
            )
    return AdvanceResult(current, n, linear_iterations, newton_iterations, path)


def simulate(dynamics, state, stepper, *, t_end: float, interval: float, h: float):
    """Advance over ``[0, t_end]``, recording the state every ``interval``.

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
    for i in range(n_intervals):
        state = advance(dynamics, state, stepper, times[i + 1] - times[i], h).state
        states.append(state)
    return times, states

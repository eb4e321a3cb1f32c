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

With a ``tolerance > 0`` the substeps are chosen adaptively instead
(:func:`advance_adaptive`): ``h`` is then the largest step, and each step is
accepted when its embedded error estimate is within the tolerance.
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
    ``"dense"``, ``"banded"``, ``"sparse_lu"``, ``"cg"``, ``"factorized_once"``).
    """

    state: object
    substeps: int
    linear_iterations: int
    newton_iterations: int
    path: str = "explicit"
    #: adaptive stepping only: steps tried and rejected, and the step the controller proposes next
    rejected_steps: int = 0
    next_step: float = 0.0


def is_finite_state(state) -> bool:
    if isinstance(state, np.ndarray):
        return bool(np.all(np.isfinite(state)))
    return state.is_finite()


def advance(dynamics, state, stepper, H: float, h: float, *, closed_form: bool = True,
            tolerance: float = 0.0, first_step: float = 0.0) -> AdvanceResult:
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
    tolerance : float
        0: ``ceil(H / h)`` equal substeps. Above 0: adaptive substeps of at
        most ``h`` (see :func:`advance_adaptive`), starting with ``first_step``
        (0: ``h``); only for steppers with an error estimate.

    Raises
    ------
    StepFailure
        If a substep fails (linear or Newton solve) or produces a non-finite
        state. ``state`` itself is untouched, so the caller keeps the last good
        state.
    """
    if tolerance != 0.0:
        if not (math.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"the `tolerance` must be non-negative and finite (0 for fixed steps), got {tolerance!r}.")
        return advance_adaptive(dynamics, state, stepper, H, h, tolerance, first_step)
    n = substep_count(H, h)
    dt = H / n
    multistep = stepper.history_length > 0
    if closed_form and not multistep:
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
    current, previous = state, None
    for substep in range(n):
        try:
            # An exploding explicit run overflows; that is detected and
            # reported below, so numpy's own overflow warnings are only noise.
            with np.errstate(over="ignore", invalid="ignore"):
                if multistep:  # the previous substep of this interval (None at the first)
                    previous, (current, stats) = current, stepper.step(dynamics, current, dt, previous)
                else:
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


#: Step-size controller: safety factor and the bounds of the change per step.
STEP_SAFETY, STEP_GROWTH_MAX, STEP_SHRINK_MAX = 0.9, 5.0, 0.2
#: An adaptive step below this fraction of the interval ends the attempt.
MIN_STEP_FRACTION = 1e-12


def _flat(state) -> np.ndarray:
    return state if isinstance(state, np.ndarray) else np.concatenate([state.x, state.v])


def advance_adaptive(dynamics, state, stepper, H: float, h_max: float, tolerance: float,
                     first_step: float = 0.0) -> AdvanceResult:
    """Advance over ``H`` with steps of at most ``h_max`` (0: ``H``) chosen by error control.

    A step is accepted when its embedded estimate ``e`` (``stepper.step_with_error``)
    satisfies ``max_i |e_i| / (tol (1 + max(|y0_i|, |y1_i|))) <= 1`` (absolute and
    relative tolerance both ``tol``, on every position and velocity), and the next
    step is ``h * clip(0.9 err^(-1/2), 0.2, 5)`` (the estimates are of first-order
    companions, local error ``O(h^2)``); no growth right after a rejection. A step
    whose solve fails or whose result is not finite counts as rejected. The last
    step is shortened to end exactly at ``H``; ``next_step`` is what the
    controller proposes for the next interval.

    Raises
    ------
    StepFailure
        When the stepper has no error estimate, when the step falls below
        ``1e-12 H``, or after :data:`MAX_STEPWISE_SUBSTEPS` trials.
    """
    step_with_error = getattr(stepper, "step_with_error", None)
    if step_with_error is None:
        raise StepFailure(f"method {stepper.name!r} has no error estimate, so it cannot step adaptively "
                          f"(tolerance {tolerance:g}); use tolerance = 0 or an adaptive method")
    h_max = H if h_max == 0 else min(h_max, H)
    dt = min(first_step, h_max) if first_step > 0 else h_max
    elapsed = 0.0
    accepted = rejected = linear_iterations = 0
    just_rejected = False
    current = state
    path = "explicit"
    proposal = dt
    while elapsed < H:
        remaining = H - elapsed
        last = dt >= remaining * (1.0 - 1e-12)
        trial = remaining if last else dt
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                candidate, stats, error = step_with_error(dynamics, current, trial)
            linear_iterations += stats.linear_iterations
            y0, y1 = _flat(current), _flat(candidate)
            with np.errstate(over="ignore", invalid="ignore"):
                scale = tolerance * (1.0 + np.maximum(np.abs(y0), np.abs(y1)))
                err = float(np.max(np.abs(error) / scale)) if error.size else 0.0
            if not (math.isfinite(err) and is_finite_state(candidate)):
                err = math.inf
        except StepFailure as failure:
            linear_iterations += failure.linear_iterations
            err = math.inf
        if err <= 1.0:
            current, path = candidate, stats.solver
            elapsed = H if last else elapsed + trial
            accepted += 1
            growth = STEP_GROWTH_MAX if err == 0 else min(STEP_GROWTH_MAX, STEP_SAFETY * err ** -0.5)
            if just_rejected:
                growth = min(growth, 1.0)
            proposal = min(h_max, max(trial, dt if last else 0.0) * growth)
            dt, just_rejected = proposal, False
        else:
            rejected += 1
            shrink = STEP_SHRINK_MAX if not math.isfinite(err) else max(STEP_SHRINK_MAX, STEP_SAFETY * err ** -0.5)
            dt, just_rejected = trial * shrink, True
            if dt < MIN_STEP_FRACTION * H:
                raise StepFailure(
                    f"adaptive {stepper.name}: the step fell to {dt:g} s after {accepted} accepted and {rejected} "
                    f"rejected steps, {elapsed:g} s into the interval of {H:g} s; the tolerance {tolerance:g} cannot be met",
                    linear_iterations=linear_iterations)
        if accepted + rejected > MAX_STEPWISE_SUBSTEPS:
            raise StepFailure(f"adaptive {stepper.name}: more than {MAX_STEPWISE_SUBSTEPS} steps in one interval of "
                              f"{H:g} s at tolerance {tolerance:g}; loosen the tolerance", linear_iterations=linear_iterations)
    return AdvanceResult(current, accepted, linear_iterations, 0, path, rejected, proposal)


def simulate(dynamics, state, stepper, *, t_end: float, interval: float, h: float, tolerance: float = 0.0):
    """Advance over ``[0, t_end]``, recording the state every ``interval``.

    With ``tolerance > 0`` each interval steps adaptively (``h`` the largest
    step), starting from the step the previous interval's controller proposed.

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
    first_step = 0.0
    for i in range(n_intervals):
        result = advance(dynamics, state, stepper, times[i + 1] - times[i], h, tolerance=tolerance, first_step=first_step)
        state, first_step = result.state, result.next_step
        states.append(state)
    return times, states

"""Never silently wrong: the checks a step must pass before its state is returned.

A step of an implicit method on a mass-spring scene is refused
(:class:`~integrator.errors.StepFailure`) when its state is not finite or when
it created energy: a passive scene
(springs damped along themselves, linear damping, penalty lines, gravity, a
dragging force held over the step) cannot, so a step that created more than
:data:`ENERGY_GAIN_LIMIT` of the energy it moved
(:meth:`~integrator.model.system.MassSpringSystem.energy_balance`) went
wrong, however finite its numbers. The executor redoes a refused step in
halves. An explicit method's step is refused only when it is not finite (an
energy test cannot tell its correct first-order drift from a blow-up within one
step, :func:`checked_step`); its whole interval is refused when it created far more
energy than the scene held and its loads could give (:func:`check_explicit_interval`):
a blow-up past its stability bound, the lesson it is here to show, with finite numbers.

The closed forms (decoupled and coupled linear scenes) are checked once per
prepared interval: a passive mode (``lam <= 0``, or ``kappa, gamma <= 0``)
whose numerical map grows its amplitude by more than
:data:`AMPLITUDE_GROWTH_LIMIT` over the interval is not physical
(:func:`first_order_growth`, :func:`second_order_growth`).

The measurements that set the limits are in docs/methods.md ("Never silently wrong").
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import StepFailure

#: A step may create at most this fraction of the energy it moves. Correct steps of the
#: implicit methods on the tests' scenes create at most a few percent (docs/methods.md);
#: the steps that went wrong created about as much as they moved.
ENERGY_GAIN_LIMIT = 0.05
#: A linearized step's springs may miss at most this multiple of the forces the step involves in tension
#: (MassSpringSystem.linearization_error): beyond, the step extrapolated a rotation into stretch. Correct
#: steps on the tests' scenes miss at most a quarter (docs/methods.md).
LINEARIZATION_LIMIT = 1.0
#: A first-order explicit method's interval may create at most this multiple of the energy the scene held
#: and its loads could give (MassSpringSystem.interval_growth): a blow-up past the stability bound passes it
#: within an interval (explicit Euler at h w = 220 gains 5e4 per step), a correct first-order drift from
#: rest (1x) or symplectic Euler's energy swing near h w = 2 (up to about 40x at h w = 1.9) does not.
EXPLICIT_GROWTH_LIMIT = 1e3
#: The same for an explicit method of higher order (dopri5), which has neither that drift nor that swing:
#: its correct intervals create about 1e-7 of it (cloth:100 at h = 1.5e-4) and its blow-ups just past the
#: bound start slowly (cloth:100 at h = 2e-4: 2e-6, 1e-4, 0.019, then 4.3 in the fourth 0.05 s; at
#: 2.5e-4: 4.8 in the first), so the implicit methods' step limit holds it (docs/methods.md). Not on a
#: scene with motion ports: their drivers' work over an interval is the trapezoidal rule's over its ends
#: (MassSpringSystem.drive_work), which misses several percent of it on a swinging tether.
HIGHER_ORDER_GROWTH_LIMIT = ENERGY_GAIN_LIMIT
#: The energy limit as an amplitude: a passive linear mode may not grow by more over an interval.
AMPLITUDE_GROWTH_LIMIT = math.sqrt(1.0 + ENERGY_GAIN_LIMIT)


def is_finite_state(state) -> bool:
    if isinstance(state, np.ndarray):
        return bool(np.all(np.isfinite(state)))
    return state.is_finite()


def checked_step(dynamics, method, state, dt: float, memory=None, solver=None, error_norm=None):
    """``method.step``, refused (:class:`StepFailure`) when its result is not finite or not physical.

    Not physical: the step created more than :data:`ENERGY_GAIN_LIMIT` of
    the energy it moved (a mass-spring scene, or a first-order system that
    states its energy balance); or, for a method computed with the Jacobian
    at the step's start (``method.linearized``) on a mass-spring scene, the
    springs' tensions left that linearization by more than
    :data:`LINEARIZATION_LIMIT` times the forces of the step.
    """
    # An exploding explicit run overflows; that is detected here, so numpy's own overflow warnings are only noise.
    with np.errstate(over="ignore", invalid="ignore"):
        result = method.step(dynamics, state, dt, memory, solver=solver, error_norm=error_norm)
        new = result.state
        if not is_finite_state(new):
            raise StepFailure(f"{method.name} produced a non-finite state (step {dt:g} s)",
                              linear_iterations=result.stats.linear_iterations,
                              newton_iterations=result.stats.newton_iterations)
        # every mass-spring system has it; a first-order system may (its protocol, integrator.model.first_order).
        # Not for explicit methods: explicit Euler's first step from rest creates as much energy as it moves
        # (first order: the velocity moves, the position not yet) and symplectic Euler's energy swings by
        # about h w of itself near its bound h w = 2, both correct to their order; an energy test cannot tell
        # them from a blow-up in one step: the interval's energy is checked instead (check_explicit_interval).
        if method.explicit:
            return result
        balance = dynamics.energy_balance if dynamics.order == 2 else getattr(dynamics, "energy_balance", None)
        if balance is not None:
            linearized_at = state if method.linearized and dynamics.order == 2 else None
            check_physical(dynamics, method, state, new, dt, result.stats, balance=balance,
                           linearized_at=linearized_at)
    return result


def checked_correction(dynamics, method, state, refused, dt: float, solver):
    """``method.corrected`` of a step from ``state`` that the guard refused in ``refused``: ``(state, stats)``,
    refused in its turn (:class:`StepFailure`) when not finite or not physical.

    Not physical: :func:`checked_step`'s tests, each of its model: the energy from ``state``, the
    linearization from ``refused`` (where the correction was linearized).
    """
    with np.errstate(over="ignore", invalid="ignore"):
        corrected, stats = method.corrected(dynamics, state, refused, dt, solver)
        if not is_finite_state(corrected):
            raise StepFailure(f"{method.name}'s corrected step of {dt:g} s is not finite",
                              linear_iterations=stats.linear_iterations)
        check_physical(dynamics, method, state, corrected, dt, stats, balance=dynamics.energy_balance,
                       linearized_at=refused, corrected=True)
    return corrected, stats


def check_physical(dynamics, method, state, new, dt: float, stats, *, balance, linearized_at=None,
                   corrected: bool = False) -> None:
    """Refuse (:class:`StepFailure`, ``not_physical``, with ``new`` as the refused state) a step from ``state`` to
    ``new`` that created more than :data:`ENERGY_GAIN_LIMIT` of the energy it moved (``balance``), or whose
    springs' tensions left the model linear at ``linearized_at`` (None: no linearization to hold) by more than
    :data:`LINEARIZATION_LIMIT` times the forces. ``corrected``: the step is a correction
    (:func:`checked_correction`), and the messages say so."""
    step = "corrected step" if corrected else "step"
    gain, scale = balance(state, new)
    if not gain <= ENERGY_GAIN_LIMIT * scale:
        what = f"one step of {dt:g} s, corrected" if corrected else f"one step of {dt:g} s"
        raise StepFailure(energy_message(method, gain, scale, what),
                          linear_iterations=stats.linear_iterations, newton_iterations=stats.newton_iterations,
                          not_physical=True, refused=new)
    if linearized_at is not None:
        error, forces = dynamics.linearization_error(linearized_at, new, dt)
        if not error <= LINEARIZATION_LIMIT * forces:
            model = "the correction" if corrected else "the step"
            raise StepFailure(
                f"{method.name}'s {step} of {dt:g} s left its linearization: a spring's tension is "
                f"{error:.3g} N off the model linear in {model}, against forces of {forces:.3g} N",
                linear_iterations=stats.linear_iterations, not_physical=True, refused=new)


def check_explicit_interval(method, gain: float, held: float, seconds: float, step: float, *,
                            driven: bool = False) -> None:
    """Refuse (:class:`StepFailure`) an explicit method's interval that blew up while staying finite.

    An explicit step is checked for a finite state only (:func:`checked_step`); over a whole
    interval a blow-up past the stability bound creates far more energy (``gain``) than the scene
    held at its start, its loads' work and what they could give (``held``,
    :meth:`~integrator.model.system.MassSpringSystem.interval_growth`): :func:`explicit_growth_limit`
    (``driven``: the scene has motion ports).
    """
    limit = explicit_growth_limit(method, driven)
    if not gain <= limit * held:
        raise StepFailure(
            f"{method.name} created {gain:.3g} J over the interval of {seconds:g} s, more than "
            f"{limit:g} times the {held:.3g} J of its start, its loads' work and what they could give: a blow-up "
            f"past its stability bound at steps of {step:g} s, not physical; reduce `h` or use an implicit method")


def explicit_growth_limit(method, driven: bool = False) -> float:
    """How much of the energy held an explicit method's interval may create: :data:`EXPLICIT_GROWTH_LIMIT` for the
    first-order methods (their drift and swing are correct) and on a ``driven`` scene (motion ports: the drivers'
    work over the interval is only estimated), :data:`HIGHER_ORDER_GROWTH_LIMIT` otherwise."""
    return EXPLICIT_GROWTH_LIMIT if method.order < 2 or driven else HIGHER_ORDER_GROWTH_LIMIT


def energy_message(method, gain: float, scale: float, what: str) -> str:
    fraction = gain / scale if scale > 0 else math.inf
    return (f"{method.name} created {gain:.3g} J in {what}, {fraction:.2g} of the {scale:.3g} J it moved "
            "(a passive scene creates none): not physical")


def first_order_growth(a_minus_1: float, lam: float, n: int) -> float:
    """``log |a|^n``: how much ``n`` steps of ``X -> a X + c b`` grow a passive mode (``lam <= 0``; else 0)."""
    if lam > 0:
        return 0.0
    return n * math.log(abs(1.0 + a_minus_1)) if a_minus_1 != -1.0 else -math.inf


def second_order_growth(S, kappa: float, gamma: float, n: int) -> float:
    """``log rho(S)^n`` for a passive oscillator's one-step map ``S`` (``kappa, gamma <= 0``; else 0)."""
    if kappa > 0 or gamma > 0:
        return 0.0
    (s00, s01), (s10, s11) = S
    half_trace, determinant = 0.5 * (s00 + s11), s00 * s11 - s01 * s10
    discriminant = half_trace * half_trace - determinant
    if discriminant >= 0:
        root = math.sqrt(discriminant)
        radius = max(abs(half_trace + root), abs(half_trace - root))
    else:  # complex pair: |lambda|^2 = det
        radius = math.sqrt(determinant)
    return n * math.log(radius) if radius > 0 else -math.inf


def growth_message(method, growth: float, n: int, dt: float) -> str:
    factor = f"{math.exp(growth):.3g}" if growth < 700 else f"e^{growth:.3g}"
    return (f"{method.name} grows a decaying mode by {factor} in {n} substeps of {dt:g} s "
            "(a passive scene's modes do not grow): not physical")


def halving_advice(dynamics, state, step: float | None = None, *, not_physical: bool = True) -> str | None:
    """What to do about a step refused even in its smallest pieces (of ``step`` s): reduce ``h``, unless the
    scene's springs are stiffer than double precision carries, beside their masses at that step
    (:meth:`~integrator.model.system.MassSpringSystem.stiff_cluster`) or against its loads at any step
    (:meth:`~integrator.model.system.MassSpringSystem.roundoff_note`): then halving cannot help, and the
    refusal says why. A step refused for another reason than ``not_physical`` (a linear solve that
    failed, a singular matrix) gets only the first note, else None."""
    system = getattr(dynamics, "system", None)
    cluster = None if step is None or system is None or not hasattr(system, "stiff_cluster") else (
        system.stiff_cluster(step))
    if cluster is not None:
        return f"{cluster.description()}; make it softer ({cluster.softer()}) or a rigid link of a coarser scene"
    if not not_physical:
        return None
    note = None if system is None or not hasattr(system, "roundoff_note") else system.roundoff_note(
        state, getattr(dynamics, "drag", None))
    return "reduce `h`" if note is None else note

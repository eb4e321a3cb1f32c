"""Where a step stands against a method's stability bound, for the particle on a penalty line.

Order 1 (``X' = [fx, fy - k y]``) decays at the rate ``k``; order 2
(``m x'' = f - k y - c v``) oscillates at ``sqrt(k / m)`` with the damping ratio
``c / (2 sqrt(k m))``. :meth:`~integrator.methods.base.Method.stable_step_limit`
gives each method's bound for that rate; this module turns it into the sentence
the FMU adds to a refusal or a warning.
"""

from __future__ import annotations

import math


def particle_rate(order: int, k: float, m: float, c: float) -> tuple[float, float, str]:
    """``(rate, damping_ratio, product)``: the particle's fastest rate, its damping ratio, and how the
    step-times-rate product is written (``h*k`` or ``h*sqrt(k/m)``)."""
    if order == 1:
        return k, 0.0, "h*k"
    damping_ratio = c / (2.0 * math.sqrt(k * m)) if k * m > 0 else math.inf  # (k m may underflow to 0)
    return math.sqrt(k / m), damping_ratio, "h*sqrt(k/m)"


def particle_stability_note(method, order: int, k: float, m: float, c: float, substep: float) -> str:
    """Where ``substep`` stands against ``method``'s stability bound ('' when inside it)."""
    rate, damping_ratio, product = particle_rate(order, k, m, c)
    limit = method.stable_step_limit(order, rate, damping_ratio)
    if math.isinf(limit) or substep <= limit:
        return ""
    if limit == 0:
        return (f"; {product} = {substep * rate:g}: {method.name} is unstable for an undamped "
                f"oscillator at any step; use method 'implicit_euler' or 'symplectic_euler'")
    return (f"; {product} = {substep * rate:g} exceeds {method.name}'s stability bound "
            f"{product} <= {limit * rate:g}: use h < {limit:g} s or method 'implicit_euler'")

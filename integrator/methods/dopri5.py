"""Dormand and Prince's 5(4) pair (DOPRI5): the explicit method for scenes that are not stiff at the accuracy asked."""

from __future__ import annotations

from .runge_kutta import ButcherTableau, ExplicitRungeKutta

#: Dormand and Prince (1980), the pair of ``scipy.integrate.RK45`` and ``ode45``: order 5,
#: embedded order 4, seven stages, the last at the new point (first-same-as-last).
DOPRI5_TABLEAU = ButcherTableau(
    a=((),
       (1 / 5,),
       (3 / 40, 9 / 40),
       (44 / 45, -56 / 15, 32 / 9),
       (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
       (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
       (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)),
    b=(35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0),
    b_hat=(5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40),
)


class Dopri5(ExplicitRungeKutta):
    """DOPRI5: explicit, order 5 with an embedded order-4 estimate, adaptive (PI control).

    Stable for ``h k`` up to about 3.3 on ``x' = -k x`` and ``h w`` up to about 1.0
    on an undamped oscillator (found on its stability function): for stiff
    scenes the controller holds it there, and an implicit method is cheaper.
    Six force evaluations per step compiled (the seventh, at the new point, is the
    next step's first); the numpy step, stateless, evaluates all seven.
    """

    name = "dopri5"
    tableau = DOPRI5_TABLEAU
    order = 5
    error_order = 4
    stability = "explicit: h k <= 3.3 (first order), h w <= 1.0 on an undamped oscillator"

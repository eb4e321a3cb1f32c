"""Alexander's L-stable two-stage SDIRK, linearized at the step's start: a two-stage Rosenbrock method."""

from __future__ import annotations

import math

from .rosenbrock import RosenbrockMethod, RosenbrockTableau

#: The root of gamma^2 - 2 gamma + 1/2 = 0 in (0, 1), which makes the method
#: L-stable and second order.
SDIRK2_GAMMA = 1.0 - math.sqrt(0.5)

#: ``(I - gamma h J) K_1 = f(y0)``, ``(I - gamma h J) K_2 = f(y0 + (1 - gamma) h K_1)``,
#: ``y1 = y0 + h ((1 - gamma) K_1 + gamma K_2)``; in transformed stages
#: ``U_i = gamma h K_i``: ``a_21 = m_1 = (1 - gamma) / gamma``, ``m_2 = 1``. The
#: estimate is ``y1 - y_hat`` with the first-order ``y_hat = y0 + h K_1``, that
#: is ``U_2 - U_1``, filtered.
SDIRK2_TABLEAU = RosenbrockTableau(
    gamma=SDIRK2_GAMMA,
    a=((), ((1.0 - SDIRK2_GAMMA) / SDIRK2_GAMMA,)),
    c=((), (0.0,)),
    m=((1.0 - SDIRK2_GAMMA) / SDIRK2_GAMMA, 1.0),
    e=(-1.0, 1.0),
    filter_error=True,
)


class SDIRK2(RosenbrockMethod):
    """Alexander's L-stable two-stage SDIRK, ``gamma = 1 - 1/sqrt(2)``, stages linearized at ``y0``.

    Order 2 (the linearization meets the Rosenbrock order-2 condition
    ``b2 alpha21 = 1/2 - gamma`` exactly because ``gamma^2 - 2 gamma + 1/2 = 0``),
    L-stable: ``R(z) = (1 + (1 - 2 gamma) z) / (1 - gamma z)^2 -> 0``. Two
    solves with one matrix per step; a third, with the same matrix, filters
    the embedded first-order error estimate for adaptive stepping.
    """

    name = "sdirk2"
    tableau = SDIRK2_TABLEAU
    order = 2
    error_order = 1
    l_stable = True
    stability = "L-stable (A-stable, R(z) -> 0 as z -> -inf)"

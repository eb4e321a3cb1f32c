"""The trapezoidal rule, linearized: a one-stage Rosenbrock method with ``gamma = 1/2``."""

from __future__ import annotations

from .rosenbrock import RosenbrockMethod, RosenbrockTableau

#: ``(I - h/2 J) U_1 = h/2 f(y0)``, ``y1 = y0 + 2 U_1`` (= ``y0 + h K`` with ``(I - h/2 J) K = f(y0)``).
TRAPEZOIDAL = RosenbrockTableau(gamma=0.5, a=((),), c=((),), m=(2.0,))


class Trapezoidal(RosenbrockMethod):
    """The trapezoidal rule, linearized: ``(I - h/2 J) K = f(y0)``, ``y1 = y0 + h K``.

    Order 2. A-stable, not L-stable: ``R(z) = (1 + z/2) / (1 - z/2)``,
    ``|R(i w h)| = 1``, so an undamped linear oscillator keeps its energy
    exactly at any step (the energy-conserving choice); very stiff
    components ring (``R -> -1``) instead of decaying. One solve per step;
    no error estimate.
    """

    name = "trapezoidal"
    tableau = TRAPEZOIDAL
    order = 2
    stability = "A-stable (|R| = 1 on the imaginary axis: no numerical damping), not L-stable"

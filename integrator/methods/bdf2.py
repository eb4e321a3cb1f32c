"""Two-step BDF, linearized: the multistep method, its history passed from step to step as ``memory``."""

from __future__ import annotations

from .core import flat, linearize
from .base import MAX_HALVINGS, Method, StepResult
from .sdirk2 import SDIRK2

_STARTUP = SDIRK2()


class BDF2(Method):
    """Two-step BDF, linearized at ``y_n``: ``3/2 y_{n+1} - 2 y_n + 1/2 y_{n-1} = h f(y_{n+1})``.

    With ``y_{n+1} = y_n + (2h/3) K``: ``(I - 2h/3 J) K = f(y_n) + (y_n - y_{n-1}) / (2h)``.
    Order 2, A- and L-stable (both roots of the characteristic polynomial
    go to 0 as ``h lambda -> -inf``); one linear solve per step. Constant
    steps only. ``memory`` is the previous state ``y_{n-1}`` (flat); without
    one (an interval's first step: the input may have changed) it takes an
    SDIRK2 step, which keeps the global order 2.
    """

    name = "bdf2"
    order = 2
    l_stable = True
    history = True
    linear_map_available = False
    stability = "A- and L-stable (constant step)"
    compiled = True
    linearized = True

    def compiled_interval(self, kernels, scene, layout):
        return kernels.bdf2_fixed.prepared(max_halvings=MAX_HALVINGS, scene=scene, layout=layout,
                                            startup=_STARTUP.compiled_coefficients(kernels))

    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        if memory is None:
            started = _STARTUP.step(dynamics, state, h, solver=solver)
            return started._replace(memory=flat(state))
        lin = linearize(dynamics, state, solver)
        y_n = lin.y0
        rate = lin.rate0 + lin.weight((y_n - memory) / (2.0 * h))
        tau = 2.0 * h / 3.0
        y1 = y_n + tau * lin.solve(rate, tau)
        return StepResult(lin.unpack(y1), lin.stats(), None, y_n)

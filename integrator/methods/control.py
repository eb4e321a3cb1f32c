"""Adaptive stepping: the error measure and the step-size controllers.

A controller is its own object (as diffrax's ``AbstractStepSizeController``):
given the step just tried and its result it decides whether to accept it and
what to try next, and carries what it must remember in a
:class:`StepProposal` (also across communication steps, and into an FMU's
state). :class:`PIController` serves every method with an embedded error
estimate, its exponents taken from the method's ``error_order``; the
extrapolated Euler brings its own order-and-step controller
(:class:`integrator.methods.extrapolation.ExtrapolationController`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class StepProposal(NamedTuple):
    """What adaptive stepping carries from one step to the next.

    Attributes
    ----------
    step : float
        The step to try next, s (0: none yet; the largest step is tried).
    order : int
        The order (extrapolation column) to try next; 0 for single-order methods.
    error : float
        The last accepted step's scaled error, the PI controller's memory (0: none).
    """

    step: float = 0.0
    order: int = 0
    error: float = 0.0


class Decision(NamedTuple):
    """A controller's verdict on a tried step: accept it or not, and what to try next."""

    accept: bool
    proposal: StepProposal


class ErrorNorm:
    """The scaled error of a step: ``max_i |e_i| / (tol (1 + max(|y0_i|, |y1_i|)))``; at most 1 is acceptable.

    Absolute and relative tolerance are both ``tol``, on every position and
    velocity (first order: every component). A non-finite error or state
    gives ``inf`` (the step is rejected).
    """

    __slots__ = ("tolerance",)

    def __init__(self, tolerance: float):
        self.tolerance = tolerance

    def __call__(self, error: np.ndarray, y0: np.ndarray, y1: np.ndarray) -> float:
        if not error.size:
            return 0.0
        with np.errstate(over="ignore", invalid="ignore"):
            scale = self.tolerance * (1.0 + np.maximum(np.abs(y0), np.abs(y1)))
            value = float(np.max(np.abs(error) / scale))
        return value if math.isfinite(value) and np.all(np.isfinite(y1)) else math.inf


#: Safety factor and the bounds of the step change per step.
STEP_SAFETY, STEP_GROWTH_MAX, STEP_SHRINK_MAX = 0.9, 5.0, 0.2


class PIController:
    """Proportional-integral step-size control (Gustafsson; Hairer and Wanner II, IV.8).

    With ``k = error_order + 1`` (the estimate's local error is ``O(h^k)``), an
    accepted step of scaled error ``err`` after one of ``err_prev`` proposes

        h_new = h * clip(0.9 * err^(-0.7 / k) * err_prev^(0.4 / k), 0.2, 5),

    the plain ``0.9 err^(-1/k)`` for the first step and after a rejection (no
    growth right after one); a rejected step retries with
    ``h * max(0.2, 0.9 err^(-1/k))``. The integral term damps the step-size
    oscillation a pure ``err^(-1/k)`` rule shows on stiff problems.
    """

    BETA1, BETA2 = 0.7, 0.4

    def __init__(self, error_order: int):
        self.error_order = error_order
        self.exponent = 1.0 / (error_order + 1)

    def __repr__(self) -> str:
        return f"PIController(error_order={self.error_order})"

    def decide(self, h: float, result, previous: StepProposal, after_rejection: bool) -> Decision:
        err = result.error
        k = self.exponent
        if err <= 1.0:
            if err == 0.0:
                growth = STEP_GROWTH_MAX
            elif previous.error > 0.0 and not after_rejection:
                growth = STEP_SAFETY * err ** (-self.BETA1 * k) * previous.error ** (self.BETA2 * k)
            else:
                growth = STEP_SAFETY * err ** -k
            growth = min(STEP_GROWTH_MAX, max(STEP_SHRINK_MAX, growth))
            if after_rejection:
                growth = min(growth, 1.0)
            return Decision(True, StepProposal(h * growth, 0, max(err, 1e-10)))
        shrink = STEP_SHRINK_MAX if not math.isfinite(err) else max(STEP_SHRINK_MAX, STEP_SAFETY * err ** -k)
        return Decision(False, StepProposal(h * shrink, 0, previous.error))

"""Explicit Runge-Kutta methods with an embedded error estimate: one class, methods as Butcher tableaus.

Stage ``i`` is ``K_i = f(y0 + h sum_{j<i} a_ij K_j)``, the solution
``y1 = y0 + h sum_i b_i K_i`` and the estimate ``h sum_i (b_i - bhat_i) K_i``.
For a mass-spring system ``f(y) = (v, M^-1 f(x, v))`` with pinned dofs at
rest. No linear solve: stable only within the method's stability region
(``stable_step_limit`` is found on the stability function derived from the
tableau), which is why they are here for the scenes that are not stiff at
the accuracy asked (all of their modes must be resolved anyway: an undamped
chain at errors below 1e-3), where they take the fewest force evaluations;
with a tolerance their controller holds the step inside the region.

On ``y' = A y + w`` stage ``i`` is ``R_i (A y0 + w)`` with
``R_i = I + h A sum_j a_ij R_j`` and ``Psi = h sum_i b_i R_i``: the closed
forms and the stability function follow, as for the implicit family.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .core import flat
from ..model.state import SecondOrderState
from .base import Method, StepResult, StepStats, free_acceleration


@dataclass(frozen=True)
class ButcherTableau:
    """An explicit Runge-Kutta method: ``a`` (row ``i``: ``a_ij`` for ``j < i``), weights ``b``, embedded ``b_hat``."""

    a: tuple
    b: tuple
    b_hat: tuple

    def __post_init__(self):
        s = len(self.b)
        a = np.zeros((s, s))
        for i in range(s):
            a[i, :i] = self.a[i]
        object.__setattr__(self, "arrays", (a, np.array(self.b, dtype=float),
                                            np.array(self.b, dtype=float) - np.array(self.b_hat, dtype=float)))

    @property
    def stages(self) -> int:
        return len(self.b)


def unweighted_rate(dynamics, y: np.ndarray) -> np.ndarray:
    """``f(y)``: ``rhs(X)``, or ``(v, M^-1 f(x, v))`` with pinned dofs at rest."""
    if dynamics.order == 1:
        return dynamics.rhs(y)
    n = y.shape[0] // 2
    return np.concatenate([y[n:], free_acceleration(dynamics, dynamics.forces(y[:n], y[n:]))])


class ExplicitRungeKutta(Method):
    """An explicit Runge-Kutta method given by its class attribute ``tableau``."""

    tableau: ButcherTableau
    explicit = True
    a_stable = False
    compiled = True
    kernel_family = "butcher"

    def step(self, dynamics, state, h, memory=None, *, solver=None, error_norm=None) -> StepResult:
        a, b, e = self.tableau.arrays
        y0 = flat(state)
        stages = np.empty((self.tableau.stages, y0.shape[0]))
        for i in range(self.tableau.stages):
            point = y0 if i == 0 else y0 + h * (a[i, :i] @ stages[:i])
            stages[i] = unweighted_rate(dynamics, point)
        y1 = y0 + h * (b @ stages)
        error = None if error_norm is None else error_norm(h * (e @ stages), y0, y1)
        if dynamics.order == 1:
            return StepResult(y1, StepStats(), error)
        return StepResult(SecondOrderState.from_flat(y1), StepStats(), error)

    def linear_increment(self, h, A):
        a, b, _ = self.tableau.arrays
        A = np.asarray(A)
        identity = np.eye(A.shape[0], dtype=A.dtype)
        stages = []
        for i in range(self.tableau.stages):
            combined = sum((a[i, j] * stages[j] for j in range(i) if a[i, j]), np.zeros_like(identity))
            stages.append(identity + h * (A @ combined))
        return h * sum(weight * stage for weight, stage in zip(b, stages) if weight)

    def stable_step_limit(self, order, rate, damping_ratio=0.0):
        """The first ``h`` where ``|R(h lambda)|`` exceeds 1 along the eigenvalue's ray (found on the derived ``R``)."""
        if rate == 0:
            return math.inf
        if order == 1:
            angle = math.pi
        elif damping_ratio >= 1:  # overdamped: the faster real eigenvalue -w (zeta + sqrt(zeta^2 - 1))
            return self._ray_limit(math.pi) / (rate * (damping_ratio + math.sqrt(damping_ratio ** 2 - 1.0)))
        else:
            angle = math.pi - math.acos(damping_ratio)
        return self._ray_limit(angle) / rate

    def _ray_limit(self, angle: float) -> float:
        """The stability boundary along ``exp(i angle)`` (a scan, then bisection), remembered per tableau and angle."""
        key = (self.tableau, round(angle, 12))
        limit = _RAY_LIMITS.get(key)
        if limit is None:
            limit = _RAY_LIMITS[key] = self._scan_ray(angle)
        return limit

    def _scan_ray(self, angle: float) -> float:
        direction = complex(math.cos(angle), math.sin(angle))
        grown = [t for t in np.linspace(1e-3, 10.0, 4000) if abs(self.stability_function(t * direction)) > 1 + 1e-12]
        if not grown:
            return 10.0
        low, high = 0.0, grown[0]
        for _ in range(50):
            middle = 0.5 * (low + high)
            low, high = (middle, high) if abs(self.stability_function(middle * direction)) <= 1 + 1e-12 else (low, middle)
        return low

    def kernel_coefficients(self, kernels):
        """The tableau as the kernels' :class:`~integrator.kernels.data.ButcherCoefficients`.

        (A method that declares no ``error_order`` steps fixed only; it is given as 0.)
        """
        a, b, e = self.tableau.arrays
        return kernels.ButcherCoefficients(a=a, b=b, e=e, error_order=int(self.error_order or 0))

    def compiled_interval(self, kernels, scene, layout):
        call = kernels.explicit_rk_fixed.prepared(scene=scene, tableau=self.compiled_coefficients(kernels))

        def run(y, steps, h, drag):
            status, done = call(y, steps, h, drag)
            return status, done, 0, False
        return run


#: (tableau, angle) -> stability boundary along that ray: a few hundred derived R(z) each.
_RAY_LIMITS: dict = {}

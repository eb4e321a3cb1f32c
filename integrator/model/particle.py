"""The slides' particle on a penalty line, in both forms.

Order 1 is :class:`~integrator.model.first_order.ParticleOnLineFirstOrder`,
``X' = [fx, fy - k y]``. Order 2 is :class:`ParticleOnLineSecondOrder`,
``m x'' = [fx, fy] + [0, -k y] - c v``: two independent damped oscillators,
one per axis, stated in that decoupled form directly (the x axis has no
spring, ``kappa = 0``). Both are linear with constant coefficients, so a
communication step has a closed form (:mod:`integrator.stepping.particle`).
Methods without a linear map, and adaptive steps, integrate the order-2
particle through :meth:`ParticleOnLineSecondOrder.bound`, the same equations
as a one-particle mass-spring scene (the steppers' second-order contract).
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

from .builders import particle_on_line_scene
from .first_order import ParticleOnLineFirstOrder
from .system import MassSpringSystem


class ParticleOnLineSecondOrder(NamedTuple):
    """``m x'' = [fx, fy] + [0, -k y] - c v`` for ``x = (x, y)``, in decoupled form."""

    k: float
    m: float = 1.0
    c: float = 0.0
    fx: float = 0.0
    fy: float = 0.0
    order = 2

    def decoupled_modes(self):
        """Per axis ``(kappa, gamma, m)`` and ``b`` of ``m p'' = b + kappa p + gamma v``."""
        return "second", ((0.0, -self.c, self.m), (-self.k, -self.c, self.m)), (self.fx, self.fy)

    def bound(self):
        """The same dynamics as a bound one-particle mass-spring system, for the generic steppers."""
        return _particle_system(self.k, self.m, self.c).bind((self.fx, self.fy))


@lru_cache(maxsize=64)
def _particle_system(k: float, m: float, c: float) -> MassSpringSystem:
    return MassSpringSystem(particle_on_line_scene(k=k, m=m, c=c))


def particle_dynamics(order: int, k: float, m: float, c: float, fx: float = 0.0, fy: float = 0.0):
    """The particle of this order as dynamics the library steps (order 2: the bound scene)."""
    if order == 1:
        return ParticleOnLineFirstOrder(k, fx, fy)
    return ParticleOnLineSecondOrder(k, m, c, fx, fy).bound()


def particle_velocity(order: int, k: float, state, fx: float, fy: float) -> tuple[float, float]:
    """The velocity the particle publishes: order 1 its rate ``f(X) = [fx, fy - k y]``; order 2 ``v``.

    ``state`` is the flat sequence of floats (``x, y`` or ``x, y, vx, vy``).
    """
    if order == 1:
        return fx, fy - k * state[1]
    return state[2], state[3]

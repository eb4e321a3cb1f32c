"""The slides' particle on a penalty line, in both forms, and its interval prepared once.

Order 1 is :class:`~integrator.first_order.ParticleOnLineFirstOrder`,
``X' = [fx, fy - k y]``. Order 2 is :class:`ParticleOnLineSecondOrder`,
``m x'' = [fx, fy] + [0, -k y] - c v``: two independent damped oscillators,
one per axis, stated in that decoupled form directly (the x axis has no
spring, ``kappa = 0``).

Both are linear with constant coefficients, so a communication step of
``n`` substeps of any method with a linear one-step map is a closed form
(:mod:`integrator.closed_form`). :func:`particle_interval` prepares it once
for a method, a step and the parameters; a call then costs a few float
operations, which is what lets the FMU's ``fmi2DoStep`` stay close to a
no-op's. Methods without a linear map, and adaptive steps, integrate the
order-2 particle through :meth:`ParticleOnLineSecondOrder.bound`, the same
equations as a one-particle mass-spring scene (the steppers' second-order
contract).
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

from .closed_form import first_order_interval, second_order_interval
from .first_order import ParticleOnLineFirstOrder
from .scenes import particle_on_line_scene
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


def particle_interval(order: int, method, dt: float, n: int, k: float, m: float, c: float):
    """``n`` substeps of ``dt`` of ``method`` on the particle, in closed form, prepared once.

    Returns ``step(state, fx, fy)``: ``(new_state, vx, vy)``, the new flat state
    (a list of floats, ``[x, y]`` for order 1, ``[x, y, vx, vy]`` for order 2)
    and the velocity it publishes (:func:`particle_velocity`), or None when
    the state is not finite. The state equals, bit for bit,
    :func:`integrator.advance` on the same dynamics, which takes the same
    closed form (:func:`integrator.closed_form.first_order_interval`).
    """
    if order == 1:
        _, rates, _ = ParticleOnLineFirstOrder(k).decoupled_modes()
        interval = first_order_interval(method, dt, n, rates)

        def step(state, fx, fy):
            new = interval(state, (fx, fy))
            return None if new is None else (new, fx, fy - k * new[1])
        return step

    _, coefficients, _ = ParticleOnLineSecondOrder(k, m, c).decoupled_modes()
    oscillators = second_order_interval(method, dt, n, coefficients)

    def step(state, fx, fy):
        moved = oscillators(state[:2], state[2:], (fx, fy))
        if moved is None:
            return None
        (x, y), (vx, vy) = moved
        return [x, y, vx, vy], vx, vy
    return step

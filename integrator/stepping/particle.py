"""The particle on a line's communication step in closed form, prepared once (what the FMU's step runs).

The particle (:mod:`integrator.model.particle`) is linear with constant
coefficients, so a communication step of ``n`` substeps of any method with a
linear one-step map is a closed form (:mod:`integrator.stepping.closed_form`);
:func:`particle_interval` prepares it once for a method, a step and the
parameters, and a call then costs a few float operations, which is what lets
the FMU's ``fmi2DoStep`` stay close to a no-op's.
"""

from __future__ import annotations

from ..model.first_order import ParticleOnLineFirstOrder
from ..model.particle import ParticleOnLineSecondOrder
from .closed_form import first_order_interval, second_order_interval


def particle_interval(order: int, method, dt: float, n: int, k: float, m: float, c: float):
    """``n`` substeps of ``dt`` of ``method`` on the particle, in closed form, prepared once.

    Returns ``step(state, fx, fy)``: ``(new_state, vx, vy)``, the new flat state
    (a list of floats, ``[x, y]`` for order 1, ``[x, y, vx, vy]`` for order 2)
    and the velocity it publishes (:func:`particle_velocity`), or None when
    the state is not finite; ``step.growth`` is the interval's growth of a
    passive mode (see :func:`integrator.stepping.closed_form.check_growth`).
    The state equals, bit for bit,
    :func:`integrator.advance` on the same dynamics, which takes the same
    closed form (:func:`integrator.stepping.closed_form.first_order_interval`).
    """
    if order == 1:
        _, rates, _ = ParticleOnLineFirstOrder(k).decoupled_modes()
        interval = first_order_interval(method, dt, n, rates)

        def step(state, fx, fy):
            new = interval(state, (fx, fy))
            return None if new is None else (new, fx, fy - k * new[1])
        step.growth = interval.growth
        return step

    _, coefficients, _ = ParticleOnLineSecondOrder(k, m, c).decoupled_modes()
    oscillators = second_order_interval(method, dt, n, coefficients)

    def step(state, fx, fy):
        moved = oscillators(state[:2], state[2:], (fx, fy))
        if moved is None:
            return None
        (x, y), (vx, vy) = moved
        return [x, y, vx, vy], vx, vy
    step.growth = oscillators.growth
    return step

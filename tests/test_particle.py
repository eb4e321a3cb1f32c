"""The particle's direct forms (integrator.model.particle): the order-2 decoupled form is the one-particle
scene's, and the prepared closed-form interval is integrator.advance's, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

import integrator as lib
from integrator.methods.stability import particle_rate
from integrator.model.particle import ParticleOnLineSecondOrder, particle_dynamics, particle_velocity
from integrator.stepping.particle import particle_interval
from integrator.stepping.plan import closed_form_applies

LINEAR_MAP_METHODS = [name for name in lib.METHODS if lib.make_method(name).linear_map_available]


def test_the_decoupled_second_order_form_has_the_scenes_modes():
    direct = ParticleOnLineSecondOrder(k=250.0, m=2.0, c=0.3, fx=1.5, fy=-4.0)
    kind, coefficients, inputs = direct.decoupled_modes()
    scene_kind, scene_coefficients, scene_inputs = direct.bound().decoupled_modes()
    assert (kind, coefficients, tuple(inputs)) == (scene_kind, scene_coefficients, tuple(scene_inputs))


@pytest.mark.parametrize("order", [1, 2])
def test_the_planner_takes_the_closed_form_for_the_direct_forms(order):
    direct = lib.ParticleOnLineFirstOrder(10.0) if order == 1 else ParticleOnLineSecondOrder(10.0)
    assert closed_form_applies(direct, lib.make_method("implicit_euler"))


K, M, C, H = 400.0, 0.5, 0.2, 0.05


def stable(method, order, substeps):
    """Whether ``method`` is inside its stability bound on the particle (outside, it is refused: tested on its own)."""
    rate, damping_ratio, _ = particle_rate(order, K, M, C)
    return H / substeps <= lib.make_method(method).stable_step_limit(order, rate, damping_ratio)


@pytest.mark.parametrize("method, order, substeps", [
    (method, order, substeps) for method in LINEAR_MAP_METHODS for order in (1, 2) for substeps in (1, 7)
    if (order == 2 or method != "symplectic_euler") and stable(method, order, substeps)])  # (symplectic: order 2 only)
def test_the_prepared_interval_is_advance_bit_for_bit(method, order, substeps):
    k, m, c, fx, fy = K, M, C, 0.7, 3.0
    start = (0.1, -0.2) if order == 1 else (0.1, -0.2, 0.3, 0.05)
    scheme = lib.make_method(method)
    interval = particle_interval(order, scheme, H / substeps, substeps, k, m, c)
    state = np.array(start) if order == 1 else lib.SecondOrderState(np.array(start[:2]), np.array(start[2:]))
    result = lib.advance(particle_dynamics(order, k, m, c, fx, fy), state, scheme, H, H / substeps)
    expected = result.state if order == 1 else result.state.flat()
    assert result.path == "closed_form"
    new, vx, vy = interval(list(start), fx, fy)
    assert new == expected.tolist()
    assert (vx, vy) == particle_velocity(order, k, new, fx, fy)


def test_an_interval_that_overflows_is_not_finite():
    explicit = lib.make_method("explicit_euler")
    assert particle_interval(1, explicit, 1.0, 2000, 1e3, 1.0, 0.0)([0.0, 1.0], 0.0, 0.0) is None

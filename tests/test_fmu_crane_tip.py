"""The CraneTip FMU (issue 23's kinematic source): its path is smooth and its outputs are the path's, it adds
up the impulse it is pulled with, and a bad path parameter is refused by name."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.crane_tip import CraneTip, tip_motion
from tests.helpers import initialized

PATH = dict(x0=1.0, y0=2.0, z0=3.0, radius=10.0, slew_angle=0.5, slew_time=4.0, heave=0.5, heave_period=6.0)


@pytest.mark.parametrize("t", [0.3, 2.0, 3.9, 5.0])
def test_the_velocity_is_the_paths_derivative(t):
    dt = 1e-6
    ahead, behind = tip_motion(t + dt, **PATH)[0], tip_motion(t - dt, **PATH)[0]
    np.testing.assert_allclose(tip_motion(t, **PATH)[1], (np.array(ahead) - behind) / (2 * dt), rtol=1e-6, atol=1e-8)


def test_the_tip_starts_at_rest_where_it_is_put():
    position, velocity = tip_motion(0.0, **PATH)
    assert position == (1.0, 2.0, 3.0) and velocity == (0.0, 0.0, 0.0)


def test_the_slew_ends_at_its_angle_and_at_rest():
    position, velocity = tip_motion(4.0, **{**PATH, "heave": 0.0})
    np.testing.assert_allclose(position, [1.0 - 10 + 10 * math.cos(0.5), 2.0 + 10 * math.sin(0.5), 3.0], atol=1e-12)
    np.testing.assert_allclose(velocity, 0.0, atol=1e-12)


def test_the_outputs_are_the_path_at_the_step_end():
    crane = initialized(CraneTip, **PATH)
    assert crane.do_step(0.0, 0.7)
    assert [crane.__dict__[f"tip.{q}"] for q in ("x", "y", "z", "vx", "vy", "vz")] == [
        *tip_motion(0.7, **PATH)[0], *tip_motion(0.7, **PATH)[1]]


def test_the_impulse_adds_up_the_forces_read():
    crane = initialized(CraneTip, **PATH)
    t = 0.0
    for force in (10.0, -4.0, 2.5):
        crane.__dict__["tip.fz"] = force
        assert crane.do_step(t, 0.1)
        t += 0.1
    assert crane.impulse_z == pytest.approx(0.85, rel=1e-12)
    assert crane.hook_load == 2.5


def test_a_zero_slew_time_is_refused_naming_it(caplog):
    crane = CraneTip(instance_name="test")
    crane.slew_time = 0.0
    crane.setup_experiment(0.0, None, None)
    crane.enter_initialization_mode()
    crane.exit_initialization_mode()
    assert "`slew_time` must be > 0" in crane._refusal


def test_the_crane_tips_state_continues_bit_for_bit(crane_unzipped):
    from tests.fmu_driver import Driven

    driven = Driven(crane_unzipped, start_values={"heave": 0.8})
    driven.set("tip.fz", -500.0)
    driven.run([0.1] * 3)
    blob, time = driven.serialized_state(), driven.time
    reference = driven.run([0.1] * 3)
    fresh = Driven(crane_unzipped, instance_name="fresh")
    fresh.restore_serialized(blob, time)
    assert fresh.get("impulse_z") == pytest.approx(-150.0, rel=1e-12)  # (the impulse is in the state)
    assert fresh.run([0.1] * 3) == reference
    driven.close()
    fresh.close()

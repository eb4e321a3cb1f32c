"""Finite but extreme inputs are stepped or refused with a reason, never an "internal error" (issue 26's rerun)."""

from __future__ import annotations

import pytest

from fmu_src.mass_spring import MassSpring
from fmu_src.particle_on_line import ParticleOnLine
from tests.helpers import initialized


def last_message(slave) -> str:
    return slave.log_queue[-1].msg if slave.log_queue else ""


#: (slave, its values, the communication steps taken, a phrase the refusal names, or None: each step is taken)
CASES = [
    # a penalty energy past 1e308 (y0^2 overflowed in Python's float power): the guard refuses the step
    (ParticleOnLine, dict(y0=1e200, tolerance=1e-6), [0.001], None),
    # an adaptive step of 5e-324 s: H / h overflows
    (ParticleOnLine, dict(h=5e-324, tolerance=1e-3), [0.5], "than can be counted"),
    (MassSpring, dict(scene="chain:10", h=5e-324, tolerance=1e-3), [0.5], "than can be counted"),
    # a max_work of 1e300 allows more trials and CG iterations than the kernels' int64 counts
    (MassSpring, dict(scene="chain:10", max_work=1e300, tolerance=1e-3), [0.1], None),
    (MassSpring, dict(scene="cloth:30", max_work=1e300), [0.01], None),
]


@pytest.mark.parametrize("cls, values, steps, refusal", CASES,
                         ids=[f"{cls.__name__}-{'-'.join(map(str, values.values()))}" for cls, values, _, _ in CASES])
def test_an_extreme_input_is_stepped_or_refused_with_its_reason(cls, values, steps, refusal):
    slave, time = initialized(cls, **values), 0.0
    for step in steps:
        taken = slave.do_step(time, step)
        message = last_message(slave)
        assert "internal error" not in message, message
        if refusal is not None:
            assert not taken and refusal in message, message
            return
        time += step if taken else 0.0


def test_an_extrapolation_step_shrunk_below_the_smallest_float_is_refused_not_divided_by():
    # k = 1e300 and steps of 5e-324 s: the controller's proposal underflows to 0
    slave = initialized(ParticleOnLine, k=1e300, method="extrapolated_euler", tolerance=1e-3)
    for time in (0.0, 5e-324):
        slave.do_step(time, 5e-324)
        assert "internal error" not in last_message(slave), last_message(slave)


def test_a_state_is_not_restored_into_an_instance_whose_initialization_was_refused():
    # the attacks' sequence: a state saved, fmi2Reset (a new instance), an initialization refused (bdf2 has no
    # error estimate for `tolerance`), the state restored: it was taken, cleared the refusal, and the next
    # step ended in "internal error TypeError" after changing `substeps`
    from fmu_src.mass_spring import MassSpring

    saved = initialized(MassSpring)
    assert saved.do_step(0.0, 0.01)
    state = saved._get_fmu_state()
    slave = MassSpring(instance_name="reset")
    slave.method, slave.tolerance = "bdf2", 1e-3
    slave.setup_experiment(0.0, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert slave._refusal is not None
    slave._set_fmu_state(state)
    assert "the instance is not initialized" in slave._restore_refused
    assert not slave.do_step(0.01, 0.01)
    assert "internal error" not in last_message(slave) and slave.substeps == 0

"""The slaves' declarations at work in-process: parameters forget the step plan, the internal
state is the declared fields, and FMU states of the older format versions still load."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import integrator as lib
from fmu_src.drag_controller import DragController
from fmu_src.fmu_state import READABLE_VERSIONS, STATE_VERSION
from fmu_src.mass_spring import MassSpring
from fmu_src.particle_on_line import ParticleOnLine

DATA = Path(__file__).resolve().parent / "data"
SLAVES = {"ParticleOnLine": ParticleOnLine, "MassSpring": MassSpring, "DragController": DragController}


def initialized(cls, **values):
    slave = cls(instance_name="declared")
    for name, value in values.items():
        setattr(slave, name, value)
    slave.setup_experiment(0.0, None, None)
    slave.exit_initialization_mode()
    assert slave._refusal is None, slave._refusal
    return slave


def old_blob(model: str) -> bytes:
    """A state written by the code of version 2 (commit 4bda63d^), kept in tests/data."""
    return (DATA / f"{model}-state-v2.json").read_bytes().strip()


def restored(model: str):
    blob = old_blob(model)
    variables = json.loads(blob)["variables"]
    fixed = {name: variables[name] for name in ("scene", "order") if name in variables}
    slave = initialized(SLAVES[model], **fixed)
    slave._set_fmu_state(SLAVES[model]._fmu_state_from_bytes(blob))
    assert slave._restore_refused is None, slave._restore_refused
    return slave, json.loads(blob)


def test_setting_a_parameter_forgets_the_plan():
    slave = initialized(ParticleOnLine)
    assert slave.do_step(0.0, 0.1) and slave._plan is not None
    slave.k = 5.0
    assert slave._plan is None


def test_setting_an_input_or_an_output_keeps_the_plan():
    slave = initialized(ParticleOnLine)
    slave.do_step(0.0, 0.1)
    plan = slave._plan
    slave.fy, slave.x = 3.0, 9.0
    assert slave._plan is plan


def test_the_next_step_uses_the_new_parameter():
    slave = initialized(ParticleOnLine, fy=10.0, h=0.0)
    slave.do_step(0.0, 1.0)
    slave.k = 5.0
    slave.do_step(1.0, 1.0)
    y = slave.y
    expected = lib.advance(lib.ParticleOnLineFirstOrder(5.0, 0.0, 10.0), np.array([0.0, 10.0 / 1001.0]),
                           lib.make_method("implicit_euler"), 1.0, 0.0).state[1]
    assert y == pytest.approx(expected, rel=1e-14)


@pytest.mark.parametrize("model", SLAVES)
def test_the_internal_state_holds_exactly_the_declared_fields(model):
    slave = initialized(SLAVES[model])
    internal = slave._get_fmu_state()["internal"]
    assert list(internal) == ["refusal", "time", *[field.name for field in SLAVES[model].INTERNAL_STATE]]


def test_the_format_reads_every_documented_version():
    assert READABLE_VERSIONS == tuple(range(2, STATE_VERSION + 1))


@pytest.mark.parametrize("model", SLAVES)
def test_a_version_2_state_restores_its_variables(model):
    slave, blob = restored(model)
    assert {name: getattr(slave, name) for name in blob["variables"]} == blob["variables"]


def test_a_version_2_particle_state_restores_the_state_and_the_step_hint():
    slave, blob = restored("ParticleOnLine")
    internal = blob["internal"]
    assert slave._state == internal["state"]["x"] + internal["state"]["v"]
    assert slave._proposal == lib.StepProposal(internal["step_hint"], 0, 0.0)


def test_a_version_2_mass_spring_state_restores_positions_and_velocities():
    slave, blob = restored("MassSpring")
    assert slave._state.x.tolist() == blob["internal"]["state"]["x"]
    assert slave._state.v.tolist() == blob["internal"]["state"]["v"]


def test_a_variable_added_since_version_2_keeps_the_instances_value():
    slave = initialized(MassSpring, scene="chain:3", max_work=123.0)
    slave._set_fmu_state(MassSpring._fmu_state_from_bytes(old_blob("MassSpring")))
    assert slave.max_work == 123.0


@pytest.mark.parametrize("model", SLAVES)
def test_a_version_2_state_continues_from_the_hosts_next_point(model):
    """Version 2 did not record the communication point: the host's next one is taken, then kept."""
    slave, _ = restored(model)
    assert slave.do_step(0.3, 0.1), slave.log_queue[-1].msg
    assert not slave.do_step(0.7, 0.1)  # tracked again from there


def test_a_version_2_particle_continues_as_the_library_does():
    slave, blob = restored("ParticleOnLine")
    internal, variables = blob["internal"], blob["variables"]
    state = lib.SecondOrderState(np.array(internal["state"]["x"]), np.array(internal["state"]["v"]))
    dynamics = lib.MassSpringSystem(lib.particle_on_line_scene(k=variables["k"], m=variables["m"], c=variables["c"]))
    expected = lib.advance(dynamics.bind((variables["fx"], variables["fy"])), state,
                           lib.make_method(variables["method"]), 0.1, variables["h"], tolerance=variables["tolerance"],
                           proposal=lib.StepProposal(internal["step_hint"], 0, 0.0))
    assert slave.do_step(0.3, 0.1)
    assert (slave.x, slave.y, slave.vx, slave.vy) == tuple(expected.state.flat().tolist())

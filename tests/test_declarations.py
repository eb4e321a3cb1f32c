"""The slaves' declarations at work in-process: parameters forget the step plan, a state lacking a
declared field is refused, and the FMU states written by the code of every readable format version
still load and take the step that code took."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import integrator as lib
from fmu_src.drag_controller import DragController
from fmu_src.fmu_state import READABLE_VERSIONS
from fmu_src.mass_spring import MassSpring
from fmu_src.particle_on_line import ParticleOnLine
from tests.helpers import initialized

DATA = Path(__file__).resolve().parent / "data"
SLAVES = {"ParticleOnLine": ParticleOnLine, "MassSpring": MassSpring, "DragController": DragController}


def old_blob(model: str, version: int = 2) -> bytes:
    """A state written by the code of format ``version``, kept in tests/data (see write_state_fixtures.py there)."""
    return (DATA / f"{model}-state-v{version}.json").read_bytes().strip()


def restored(model: str, version: int = 2):
    blob = old_blob(model, version)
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


#: Each model's internal-state fields: the communication point and its declared INTERNAL_STATE.
FIELDS = [(model, name) for model, cls in SLAVES.items() for name in ("time", *(f.name for f in cls.INTERNAL_STATE))]
#: What an instance of each model is initialized with to take the others' states (a scene's positions belong to it).
SCENES = {"MassSpring": {"scene": "chain:3"}}


@pytest.mark.parametrize("model, field", FIELDS, ids=[f"{model}-{field}" for model, field in FIELDS])
def test_a_state_lacking_one_of_its_fields_is_refused_and_changes_nothing(model, field):
    source = initialized(SLAVES[model], **SCENES.get(model, {}))
    assert source.do_step(0.0, 0.05)  # another time and another state than the target's
    state = source._get_fmu_state()
    del state["internal"][field]
    target, twin = (initialized(SLAVES[model], **SCENES.get(model, {})) for _ in range(2))
    assert target.do_step(0.0, 0.02) and twin.do_step(0.0, 0.02)
    target._set_fmu_state(state)
    assert target._restore_refused is not None and "the instance is unchanged" in target._restore_refused
    assert target._get_fmu_state() == twin._get_fmu_state()


@pytest.mark.parametrize("version", READABLE_VERSIONS)
@pytest.mark.parametrize("model", SLAVES)
def test_a_state_written_by_every_readable_versions_code_restores_its_variables(model, version):
    slave, blob = restored(model, version)
    assert {name: getattr(slave, name) for name in blob["variables"]} == blob["variables"]


#: The states kept with the next step their writing code took from them (version 3 on).
CONTINUED = sorted(path.name.removesuffix("-next.json") for path in DATA.glob("*-state-v*-next.json"))


@pytest.mark.parametrize("name", CONTINUED)
def test_a_restored_state_takes_the_step_the_code_that_wrote_it_took(name):
    model, version = name.split("-state-v")
    recorded = json.loads((DATA / f"{name}-next.json").read_text())
    slave, _ = restored(model, int(version))
    assert slave.do_step(recorded["time"], recorded["step"]), slave.log_queue[-1].msg
    taken = {variable: getattr(slave, variable) for variable in recorded["variables"]}
    # The same step to round-off: since issue 22 a short chain factorizes by particle blocks,
    # not densely, which changes the last digits and the name of the solve path only.
    for variable, value in recorded["variables"].items():
        if isinstance(value, float):
            assert taken[variable] == pytest.approx(value, rel=ROUND_OFF, abs=ROUND_OFF), variable
        elif variable != "solver_path":
            assert taken[variable] == value, variable
    assert taken.get("solver_path", "").removeprefix("compiled_") in {
        recorded["variables"].get("solver_path", "").removeprefix("compiled_"), "block_tridiagonal"}


#: A restored step's agreement with the step its writing code took: round-off of the state's size.
ROUND_OFF = 1e-13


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


# -- what the review found: each a case that failed before its fix -------------------------
def scene_file(tmp_path, name: str, data: dict) -> str:
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(data))
    return str(path)


def hanging(mass: float) -> dict:
    return {"particles": {"position": [[0, 0, 0], [0, 0, -0.1], [0, 0, -0.2]], "mass": mass, "pinned": [0]},
            "springs": {"pairs": [[0, 1], [1, 2]], "stiffness": 100.0, "rest_length": None},
            "gravity": [0, 0, -9.81], "handle": 2}


def linear_chain(particles: int = 30) -> dict:
    """Zero rest lengths: a linear mid-size scene, which the planner puts on the matrix power from its second interval."""
    return {"particles": {"position": [[0, 0, -0.1 * i] for i in range(particles)], "mass": 0.1, "pinned": [0]},
            "springs": {"pairs": [[i, i + 1] for i in range(particles - 1)], "stiffness": 50.0, "rest_length": 0.0},
            "gravity": [0, 0, -9.81], "handle": particles - 1}


def test_a_second_initialization_is_refused_and_changes_nothing(tmp_path):
    """Issue 26: initializing again re-read the scene and reset the counters; FMI 2 allows one initialization
    per instance (fmi2Reset starts a new one)."""
    light, heavy = scene_file(tmp_path, "light", hanging(0.1)), scene_file(tmp_path, "heavy", hanging(10.0))
    reused = initialized(MassSpring, scene=light)
    assert reused.do_step(0.0, 0.05)
    before = (reused.z, reused.substeps, reused._time)
    reused.scene = heavy  # (in-process, past the FMI setters, which would refuse it)
    reused.enter_initialization_mode()
    reused.exit_initialization_mode()
    assert "fmi2EnterInitializationMode refused in step complete" in reused.log_queue[-2].msg
    assert "fmi2ExitInitializationMode refused in step complete" in reused.log_queue[-1].msg
    assert (reused.z, reused.substeps, reused._time) == before
    assert not reused.do_step(0.05, 0.05)  # (a refused call stands in the way of every later step)


def test_a_fixed_step_after_adaptive_ones_leaves_no_controller_memory():
    slave = initialized(ParticleOnLine, order=2, method="dopri5", tolerance=1e-6, h=0.01, fy=10.0)
    slave.do_step(0.0, 0.05)
    assert slave._proposal != lib.StepProposal()
    slave.tolerance = 0.0
    slave.do_step(0.05, 0.05)
    assert slave._proposal == lib.StepProposal()  # as advance's fixed-step result


def test_setting_a_parameter_to_its_value_keeps_the_plan():
    slave = initialized(ParticleOnLine)
    slave.do_step(0.0, 0.1)
    plan = slave._plan
    slave.k, slave.method = 1000.0, "implicit_euler"
    assert slave._plan is plan


def test_a_restored_linear_scene_continues_bit_for_bit_in_a_fresh_instance(tmp_path):
    """The planner's history (which intervals it has seen) decides when the matrix power starts: part of the state."""
    scene = scene_file(tmp_path, "linear", linear_chain())
    original = initialized(MassSpring, scene=scene, h=1e-4, fx=0.5)
    assert original.do_step(0.0, 0.06)
    blob = MassSpring._fmu_state_to_bytes(original._get_fmu_state())
    expected = []
    for step in range(1, 4):
        assert original.do_step(0.06 * step, 0.06)
        expected.append((original.solver_path, original.x, original.z, original.vz))
    fresh = initialized(MassSpring, scene=scene)
    fresh._set_fmu_state(MassSpring._fmu_state_from_bytes(blob))
    assert fresh._restore_refused is None, fresh._restore_refused
    found = []
    for step in range(1, 4):
        assert fresh.do_step(0.06 * step, 0.06)
        found.append((fresh.solver_path, fresh.x, fresh.z, fresh.vz))
    assert found == expected and expected[0][0] == "lti_power"


def test_a_state_with_a_time_but_no_state_is_refused():
    slave = initialized(ParticleOnLine)
    state = slave._get_fmu_state()
    state["internal"]["state"] = None
    slave._set_fmu_state(state)
    assert "'state' and 'time' must both be set" in slave._restore_refused
    assert slave.do_step(0.0, 0.1)


def test_a_mass_spring_state_of_another_scene_is_refused(tmp_path):
    light, heavy = scene_file(tmp_path, "light", hanging(0.1)), scene_file(tmp_path, "heavy", hanging(10.0))
    state = initialized(MassSpring, scene=light)._get_fmu_state()
    target = initialized(MassSpring, scene=heavy)
    target._set_fmu_state(state)
    assert "cannot be restored into an instance initialized with `scene`" in target._restore_refused


@pytest.mark.parametrize("values, named", [
    (dict(path="circle", radius=1e-320, speed=1.0), "`radius`"),
    (dict(path="line", speed=1e308, kc=1e10), "`speed`"),
])
def test_a_cursor_that_leaves_the_finite_range_is_refused_by_name(values, named):
    slave = initialized(DragController, **values)
    assert not slave.do_step(0.0, 10.0)
    message = slave.log_queue[-1].msg
    assert named in message and "internal error" not in message


def test_an_underflowing_mass_and_stiffness_get_no_internal_error():
    slave = initialized(ParticleOnLine, order=2, k=5e-324, m=1e-300, method="explicit_euler")
    slave.do_step(0.0, 0.1)
    assert not [record.msg for record in slave.log_queue if "internal error" in record.msg]


@pytest.mark.parametrize("model", SLAVES)
def test_value_references_are_those_of_version_2(model):
    """A state lists the variables in value-reference order: a declaration moved would renumber a host's references."""
    written_then = list(json.loads(old_blob(model))["variables"])
    declared_now = [variable.name for variable in SLAVES[model].declared()]
    added_since = [variable.name for variable in SLAVES[model].declared() if variable.added_in_state_version > 2]
    assert declared_now == written_then + added_since


@pytest.mark.parametrize("time", [math.inf, math.nan])
def test_a_current_state_with_a_time_that_is_not_finite_is_refused(time):
    slave = initialized(ParticleOnLine)
    state = slave._get_fmu_state()
    state["internal"]["time"] = time
    slave._set_fmu_state(state)
    assert "'time' must be finite" in slave._restore_refused


def test_a_scene_read_in_initialization_mode_is_loaded_once(monkeypatch):
    """libcosim reads outputs in initialization mode and then sets inputs: MassSpring initializes again, on the
    scene it already loaded (chain:485888 takes 18 s to load)."""
    import fmu_src.mass_spring as module

    loads = []
    real = module.load_scene
    monkeypatch.setattr(module, "load_scene", lambda *args, **kwargs: loads.append(args) or real(*args, **kwargs))
    slave = MassSpring(instance_name="loads")
    z = next(vr for vr, variable in slave.vars.items() if variable.name == "z")
    slave.scene = "chain:5"
    slave.setup_experiment(0.0)
    slave.enter_initialization_mode()
    hanging = slave.get_real([z])
    slave.set_real([next(vr for vr, variable in slave.vars.items() if variable.name == "fx")], [2.0])
    assert slave.get_real([z]) == hanging
    slave.exit_initialization_mode()
    assert len(loads) == 1 and slave._refusal is None and slave.z == hanging[0] < 0


def stepped_chain(monkeypatch):
    """A MassSpring on chain:5 past initialization, and the list its scene-output computations append to."""
    import fmu_src.mass_spring as module

    computed = []
    real = module.observables
    monkeypatch.setattr(module, "observables", lambda *args: computed.append(args) or real(*args))
    return initialized(MassSpring, scene="chain:5"), computed


def test_steps_compute_no_scene_output_until_a_host_reads_one(monkeypatch):
    slave, computed = stepped_chain(monkeypatch)
    for step in range(3):
        assert slave.do_step(0.01 * step, 0.01)
    assert computed == []
    energies = [slave.kinetic_energy, slave.potential_energy, slave.max_strain]
    assert len(computed) == 1 and energies[0] > 0  # (one pass for the three; the chain falls)


def test_a_refused_step_leaves_the_scene_outputs_of_the_last_state(monkeypatch):
    slave, computed = stepped_chain(monkeypatch)
    assert slave.do_step(0.0, 0.01)
    last = slave._state
    slave.fx = float("nan")
    assert not slave.do_step(0.01, 0.01)
    kinetic, potential = slave._published[0].energy(last)
    assert (slave.kinetic_energy, slave.potential_energy) == pytest.approx((kinetic, potential), rel=1e-12)

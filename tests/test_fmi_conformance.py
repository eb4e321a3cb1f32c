"""What hosts written by others rely on: output dependencies, the communication point, log categories,
set and get calls of the wrong type never fatal. Through fmpy's FMU2Slave, with a logger that records
each message's status and category."""

from __future__ import annotations

import ctypes
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException

from stiffspring.fmu_host import FMI_DISCARD, FMI_ERROR, FMI_OK, FMI_WARNING
from tests.cosim import InInitializationMode
from tests.fmu_driver import Driven

ROOT = Path(__file__).resolve().parents[1]
FMUS = ("ParticleOnLine", "MassSpring", "DragController")
START = {  # start values that make each FMU move, so a wrong dependency would show
    "ParticleOnLine": {"k": 50.0, "y0": 0.3, "vx0": 0.2, "vy0": 0.1, "fx": 1.0, "fy": 2.0},
    "MassSpring": {"scene": "chain:5", "fx": 1.0, "fy": 0.5},
    "DragController": {"path": "circle", "radius": 0.4, "x": 0.1, "y": 0.2, "vx": 0.3, "vy": -0.1},
}


@pytest.fixture(scope="module")
def unzipped(particle_unzipped, mass_spring_unzipped, drag_unzipped) -> dict[str, Path]:
    return {"ParticleOnLine": particle_unzipped, "MassSpring": mass_spring_unzipped, "DragController": drag_unzipped}


@pytest.fixture
def fmu(particle_unzipped):
    """A ParticleOnLine instance with START's values, initialized; closed after the test."""
    instance = Driven(particle_unzipped, start_values=START["ParticleOnLine"])
    yield instance
    instance.close()


def outputs_of(description) -> list[str]:
    return [v.name for v in description.modelVariables if v.causality == "output"]


# -- dependencies ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", FMUS)
def test_no_output_depends_on_an_input_while_stepping(fmu_dir, name):
    description = read_model_description(str(fmu_dir / f"{name}.fmu"))
    assert description.outputs and all(unknown.dependencies == [] for unknown in description.outputs)


@pytest.mark.parametrize("name", FMUS)
def test_sampled_outputs_do_not_move_when_an_input_is_set(unzipped, name):
    """Setting an input after a step changes no output until the next step: no direct feedthrough."""
    fmu = Driven(unzipped[name], start_values=START[name])
    try:
        assert fmu.step(0.05), fmu.refusals
        before = {output: fmu.get(output) for output in outputs_of(fmu.description)}
        for variable in fmu.description.modelVariables:
            if variable.causality == "input":
                fmu.set(variable.name, 7.5)
        assert {output: fmu.get(output) for output in before} == before
    finally:
        fmu.close()


def knowns_of(description) -> dict[str, object]:
    """The inputs and parameters a test may change before initialization, each with another valid value."""
    changed = {}
    for v in description.modelVariables:
        if v.causality not in ("input", "parameter"):
            continue
        if v.type == "Real":
            changed[v.name] = 1.5 * float(v.start or 0.0) + 0.25
        elif v.name == "order":
            changed[v.name] = 2
        elif v.name == "method":
            changed[v.name] = "explicit_euler"
        elif v.name == "path":
            changed[v.name] = "line"
    return changed


@pytest.mark.parametrize("name", FMUS)
def test_initial_outputs_depend_on_nothing_but_their_declared_dependencies(unzipped, name):
    """Changing a known the model description does not list leaves that initial output as it was."""
    description = read_model_description(str(unzipped[name]))
    declared = {u.variable.name: {d.name for d in u.dependencies} for u in description.initialUnknowns}
    assert set(declared) == set(outputs_of(description))

    def initial_outputs(changes):
        fmu = Driven(unzipped[name], start_values={**START[name], **changes})
        try:
            assert not fmu.refusals, fmu.refusals
            return {output: fmu.get(output) for output in declared}
        finally:
            fmu.close()

    reference = initial_outputs({})
    for known, value in knowns_of(description).items():
        after = initial_outputs({known: value})
        unaffected = [output for output, depends_on in declared.items() if known not in depends_on]
        assert {o: after[o] for o in unaffected} == {o: reference[o] for o in unaffected}, known


@pytest.mark.parametrize("name", FMUS)
def test_outputs_read_in_initialization_mode_are_their_initial_values(unzipped, name):
    """Issue 27: ParticleOnLine read x = y = vx = vy = 0 there (OMSimulator's first row), 0.3 after."""
    fmu = InInitializationMode(unzipped[name], start_values=START[name])
    try:
        outputs = outputs_of(fmu.description)
        during = {output: fmu.get(output) for output in outputs}
        fmu.finish()
        assert during == {output: fmu.get(output) for output in outputs} and not fmu.refusals, fmu.refusals
    finally:
        fmu.close()


#: String knowns with another valid value, beside knowns_of's
OTHER_STRINGS = {"MassSpring": {"scene": "chain:6"}}


@pytest.mark.parametrize("name", FMUS)
def test_a_known_set_in_initialization_mode_moves_only_the_outputs_declaring_it(unzipped, name):
    description = read_model_description(str(unzipped[name]))
    declared = {u.variable.name: {d.name for d in u.dependencies} for u in description.initialUnknowns}
    fmu = InInitializationMode(unzipped[name], start_values=START[name])
    try:
        moved = set()
        for known, value in {**knowns_of(description), **OTHER_STRINGS.get(name, {})}.items():
            before, was = {output: fmu.get(output) for output in declared}, fmu.get(known)
            fmu.set(known, value)
            after = {output: fmu.get(output) for output in declared}
            fmu.set(known, was)  # (each known changed alone, from START's values)
            unaffected = [output for output, depends_on in declared.items() if known not in depends_on]
            assert {o: after[o] for o in unaffected} == {o: before[o] for o in unaffected}, known
            moved |= {output for output in declared if after[output] != before[output]}
        # (the values are computed from what was set, not defaults: the particle's whole state moves)
        assert moved and (name != "ParticleOnLine" or {"x", "y", "vx", "vy"} <= moved), moved
    finally:
        fmu.close()


# -- the communication point -----------------------------------------------------------------
def test_a_step_from_another_time_is_refused_with_both_times(fmu):
    assert fmu.step(0.1)
    y = fmu.get("y")
    fmu.time = 0.5  # the host believes it is elsewhere
    assert not fmu.step(0.1)
    assert fmu.last_status == FMI_DISCARD
    assert "currentCommunicationPoint = 0.5" in fmu.refusals[-1] and "t = 0.1" in fmu.refusals[-1]
    assert fmu.get("y") == y


def test_a_step_from_the_right_time_after_a_refused_one_runs(fmu):
    assert fmu.step(0.1)
    fmu.time = 0.5
    assert not fmu.step(0.1)
    fmu.time = 0.1
    assert fmu.step(0.1), fmu.refusals


def test_round_off_of_the_hosts_time_arithmetic_is_accepted(fmu):
    """fmpy's simulate_fmu passes steps such as 0.009999999999999995 from accumulated times."""
    t = 0.0
    for k in range(100):
        fmu.time = t + 1e-15 * (-1) ** k  # a few ulps off the instance's own sum
        assert fmu.step(0.009999999999999995), fmu.refusals
        t = fmu.time


def test_a_restored_state_moves_the_instance_to_the_states_time(fmu):
    fmu.run([0.1, 0.1])
    state = fmu.fmu.getFMUstate()  # at t = 0.2
    fmu.run([0.3])
    fmu.fmu.setFMUstate(state)
    fmu.time = 0.5  # where the instance was before the restore: no longer its time
    assert not fmu.step(0.1)
    fmu.time = 0.2
    assert fmu.step(0.1), fmu.refusals
    fmu.fmu.freeFMUstate(state)


def test_a_step_after_a_refused_restore_names_the_refused_restore(fmu):
    """A master rolling back to t = 0.1 with a corrupted blob: the instance stays at 0.3 and its next
    step from 0.1 says why, instead of running from the wrong state."""
    fmu.run([0.1])
    blob = bytearray(fmu.serialized_state())
    fmu.run([0.2])
    blob[len(blob) // 2] ^= 0xFF
    assert fmu.status(fmu.restore_serialized, bytes(blob), 0.1) == FMI_ERROR  # (the refused restore's own status)
    fmu.time = 0.1
    assert not fmu.step(0.1)
    message = fmu.refusals[-1]
    assert "t = 0.3" in message and "fmi2SetFMUstate was refused" in message


def test_reset_returns_to_the_start_time(particle_unzipped):
    fmu = Driven(particle_unzipped, start_values=START["ParticleOnLine"], start_time=2.0)
    try:
        fmu.run([0.1, 0.1])
        fmu.reset(START["ParticleOnLine"], start_time=2.0)
        assert fmu.time == 2.0 and fmu.step(0.1), fmu.refusals
    finally:
        fmu.close()


@pytest.mark.parametrize("start", [math.inf, math.nan])
def test_a_non_finite_start_time_is_refused_until_reset(particle_unzipped, start):
    """Issue 26: a start at inf or NaN was accepted, and a first step then taken from any point."""
    fmu = Driven(particle_unzipped, start_values=START["ParticleOnLine"], start_time=start)
    try:
        assert fmu.last_status == FMI_ERROR  # (fmi2SetupExperiment's)
        fmu.time = 0.0
        assert not fmu.step(0.1)
        assert any("startTime" in m and "not a finite time" in m for m in fmu.errors), fmu.errors
        fmu.reset(START["ParticleOnLine"], start_time=0.0)
        assert fmu.step(0.1), fmu.refusals
    finally:
        fmu.close()


def test_a_substep_count_past_fmi2integer_reaches_the_host_saturated(particle_unzipped):
    """Issue 26: at h = 1e-300 pythonfmu was left an OverflowError, and fmpy raised SystemError."""
    fmu = Driven(particle_unzipped, start_values=dict(START["ParticleOnLine"], h=1e-300))
    try:
        assert fmu.step(1.0), fmu.refusals
        assert fmu.get("substeps") == 2**31 - 1
    finally:
        fmu.close()


def test_a_step_after_reset_without_initialization_is_refused_not_initialized(fmu):
    fmu.fmu.reset()
    fmu.time = 0.0
    assert not fmu.step(0.1)
    assert "not initialized" in fmu.refusals[-1] and "fmi2ExitInitializationMode" in fmu.refusals[-1]


# -- the FMI 2 state machine (issue 26) --------------------------------------------------------
def first_of(fmu: Driven, causality: str, variability: str | None = None, fmi_type: str = "Real") -> str:
    return next(name for name, v in fmu.variables.items() if v.causality == causality and v.type == fmi_type
                and (variability is None or v.variability == variability))


@pytest.mark.parametrize("name", FMUS)
def test_setting_an_output_is_refused_and_it_keeps_the_fmus_value(unzipped, name):
    fmu = Driven(unzipped[name], start_values=START[name])
    try:
        assert fmu.step(0.05), fmu.refusals
        output = first_of(fmu, "output")
        value = fmu.get(output)
        assert fmu.status(fmu.set, output, 123.0) == FMI_ERROR
        assert fmu.get(output) == value
        assert f"`{output}`" in fmu.errors[-1] and "is an output" in fmu.errors[-1]
        assert not fmu.step(0.05) and "an earlier call was refused" in fmu.refusals[-1]
    finally:
        fmu.close()


@pytest.mark.parametrize("name, parameter, value", [("MassSpring", "scene", "cloth:3"), ("ParticleOnLine", "order", 2)])
def test_a_fixed_parameter_set_after_initialization_is_refused_and_keeps_its_value(unzipped, name, parameter, value):
    fmu = Driven(unzipped[name], start_values=START[name])
    try:
        before = fmu.get(parameter)
        assert fmu.status(fmu.set, parameter, value) == FMI_ERROR
        assert fmu.get(parameter) == before
        assert f"`{parameter}`" in fmu.errors[-1] and "fixed parameter" in fmu.errors[-1]
    finally:
        fmu.close()


def test_a_tunable_parameter_and_an_input_set_after_initialization_are_taken(fmu):
    fmu.set("k", 60.0)
    fmu.set("fy", 3.0)
    assert (fmu.get("k"), fmu.get("fy")) == (60.0, 3.0) and not fmu.errors
    assert fmu.step(0.05), fmu.refusals


def test_a_step_after_terminate_is_refused(fmu):
    assert fmu.step(0.05), fmu.refusals
    fmu.fmu.terminate()
    assert not fmu.step(0.05) and fmu.last_status == FMI_DISCARD
    assert "after fmi2Terminate" in fmu.refusals[-1]


def test_nothing_is_set_after_terminate(fmu):
    fmu.fmu.terminate()
    assert fmu.status(fmu.set, "fy", 3.0) == FMI_ERROR
    assert fmu.get("fy") == START["ParticleOnLine"]["fy"]
    assert "`fy`" in fmu.errors[-1] and "after fmi2Terminate" in fmu.errors[-1]


def test_a_second_initialization_is_refused_and_the_instance_steps_on_unchanged(fmu):
    assert fmu.step(0.05), fmu.refusals
    substeps, y = fmu.get("substeps"), fmu.get("y")
    assert fmu.status(fmu.fmu.enterInitializationMode) == FMI_ERROR
    assert fmu.status(fmu.fmu.exitInitializationMode) == FMI_ERROR  # (out of initialization mode: refused)
    assert "fmi2EnterInitializationMode refused in step complete" in fmu.errors[-2]
    assert "fmi2ExitInitializationMode refused in step complete" in fmu.errors[-1]
    assert (fmu.get("substeps"), fmu.get("y")) == (substeps, y)


def test_setup_experiment_after_initialization_is_refused(fmu):
    assert fmu.status(fmu.fmu.setupExperiment, None, 0.0, 5.0) == FMI_ERROR
    assert "fmi2SetupExperiment refused in step complete" in fmu.errors[-1]
    assert not fmu.step(0.05) and "an earlier call was refused" in fmu.refusals[-1]


def test_an_instance_reset_after_terminate_initializes_and_steps_again(fmu):
    fmu.fmu.terminate()
    fmu.reset(START["ParticleOnLine"])
    assert fmu.step(0.05), fmu.refusals


def test_exit_initialization_mode_without_enter_is_refused(particle_unzipped):
    fmu = Driven(particle_unzipped, start_values=START["ParticleOnLine"])
    try:
        fmu.fmu.reset()
        fmu.fmu.setupExperiment(startTime=0.0)
        assert fmu.status(fmu.fmu.exitInitializationMode) == FMI_ERROR
        assert "must follow fmi2EnterInitializationMode" in fmu.errors[-1]
        assert not fmu.step(0.05)
    finally:
        fmu.close()


def test_exit_initialization_mode_after_terminate_is_refused_with_an_error(fmu):
    fmu.fmu.terminate()
    assert fmu.status(fmu.fmu.exitInitializationMode) == FMI_ERROR
    assert "fmi2ExitInitializationMode" in fmu.errors[-1]


# -- log statuses and categories ----------------------------------------------------------------
def test_a_refused_step_logs_with_the_discard_status_and_category(fmu):
    fmu.set("k", -1.0)
    assert not fmu.step(0.1)
    assert fmu.messages[-1].status == FMI_DISCARD and fmu.messages[-1].category == "logStatusDiscard"


def test_a_refused_initialization_logs_with_the_error_status_and_category(particle_unzipped):
    fmu = Driven(particle_unzipped, start_values={"k": -1.0})
    try:
        refusal = next(m for m in fmu.messages if "initialization refused" in m.text)
        assert refusal.status == FMI_ERROR and refusal.category == "logStatusError"
        # fmi2OK itself, the refusal then at every step: libcosim aborted its host on an fmi2Error here
        assert fmu.last_status == FMI_OK and not fmu.step(0.1) and fmu.last_status == FMI_DISCARD
    finally:
        fmu.close()


def test_a_warning_logs_with_the_warning_status_and_category(particle_unzipped):
    fmu = Driven(particle_unzipped, start_values={"k": 1e4, "h": 1e-3, "method": "explicit_euler", "y0": 0.1})
    try:
        fmu.step(0.01)
        warning = next(m for m in fmu.messages if m.status == FMI_WARNING)
        assert warning.category == "logStatusWarning"
    finally:
        fmu.close()


@pytest.mark.parametrize("name", FMUS)
def test_every_log_category_used_is_declared(fmu_dir, name):
    declared = set(read_model_description(str(fmu_dir / f"{name}.fmu")).logCategories)
    assert {"logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal"} <= {c.name for c in declared}


# -- set and get calls of the wrong type ------------------------------------------------------
def value_reference(fmu: Driven, name: str) -> int:
    return fmu.variables[name].valueReference


WRONG_CALLS = {  # name -> (call, variable or None for an unknown reference, value)
    "setReal on a String": ("setReal", "method", 1.0),
    "setInteger on a Real": ("setInteger", "k", 3),
    "setString on a Real": ("setString", "k", "fast"),
    "setReal on an unknown reference": ("setReal", None, 1.0),
    "getReal on a String": ("getReal", "method", None),
    "getInteger on an unknown reference": ("getInteger", None, None),
}


def wrong_call(fmu: Driven, call: str, variable: str | None, value) -> int:
    """The call, made; the status it returned."""
    vr = 9999 if variable is None else value_reference(fmu, variable)
    method = getattr(fmu.fmu, call)
    return fmu.status(method, [vr]) if call.startswith("get") else fmu.status(method, [vr], [value])


@pytest.mark.parametrize("case", WRONG_CALLS)
def test_a_call_of_the_wrong_type_is_refused_with_a_logged_error_naming_the_reference(fmu, case):
    call, variable, value = WRONG_CALLS[case]
    assert wrong_call(fmu, call, variable, value) == FMI_ERROR
    error = fmu.messages[-1]
    vr = 9999 if variable is None else value_reference(fmu, variable)
    assert error.status == FMI_ERROR and error.category == "logStatusError"
    assert f"value reference {vr}" in error.text
    assert ("unknown value reference" in error.text) if variable is None else (f"`{variable}`" in error.text)


@pytest.mark.parametrize("case", [c for c in WRONG_CALLS if c.startswith("set")])
def test_a_refused_set_changes_nothing(fmu, case):
    call, variable, value = WRONG_CALLS[case]
    before = {name: fmu.get(name) for name in fmu.variables}
    wrong_call(fmu, call, variable, value)
    assert {name: fmu.get(name) for name in fmu.variables} == before


@pytest.mark.parametrize("case", WRONG_CALLS)
def test_after_a_refused_call_steps_are_refused_until_reset(fmu, case):
    """The refused call returns fmi2Error (the FMU's loader turns the error the slave logs into it: pythonfmu
    returns fmi2OK); a host that goes on anyway has every step refused, naming the call."""
    call, variable, value = WRONG_CALLS[case]
    wrong_call(fmu, call, variable, value)
    assert not fmu.step(0.1) and fmu.last_status == FMI_DISCARD
    assert "an earlier call was refused" in fmu.refusals[-1]
    fmu.reset(START["ParticleOnLine"])
    assert fmu.step(0.1), fmu.refusals


def test_a_refused_get_returns_placeholders_of_the_right_length(fmu):
    """Read past fmpy (which raises on fmi2Error): the host's buffer is filled with NaN, not left as it was."""
    references = (ctypes.c_uint * 2)(value_reference(fmu, "method"), value_reference(fmu, "k"))
    values = (ctypes.c_double * 2)(1.0, 2.0)
    status = fmu.status(fmu.fmu.fmi2GetReal, fmu.fmu.component, references, 2, values)
    assert status == FMI_ERROR and all(math.isnan(v) for v in values)


def set_raw_string(fmu: Driven, vr: int, raw: bytes) -> int:
    """fmi2SetString with bytes as a C host passes them (fmpy's setString would encode a str)."""
    values = (ctypes.c_char_p * 1)(raw)
    references = (ctypes.c_uint * 1)(vr)
    try:
        fmu.fmu.fmi2SetString(fmu.fmu.component, references, 1, values)
    except FMICallException as error:
        return error.status
    return FMI_OK


def test_invalid_utf8_in_set_string_is_an_error_naming_the_byte(fmu):
    status = set_raw_string(fmu, value_reference(fmu, "method"), "expl\xecit".encode("latin-1"))
    assert status == FMI_ERROR
    assert "not valid UTF-8" in fmu.messages[-1].text and "0xec" in fmu.messages[-1].text
    assert fmu.get("method") == "implicit_euler" and fmu.step(0.1), fmu.refusals


def test_valid_utf8_in_set_string_passes(fmu):
    assert set_raw_string(fmu, value_reference(fmu, "method"), "explicit_euler".encode()) == FMI_OK
    assert fmu.get("method") == "explicit_euler"


CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {root!r})
    from tests.fmu_driver import Driven
    from tests.test_fmi_conformance import START, WRONG_CALLS, set_raw_string, value_reference, wrong_call

    for case, (call, variable, value) in WRONG_CALLS.items():
        fmu = Driven({unzipdir!r}, start_values=START["ParticleOnLine"])
        wrong_call(fmu, call, variable, value)
        assert not fmu.step(0.1)
        fmu.close()
    fmu = Driven({unzipdir!r}, start_values=START["ParticleOnLine"])
    set_raw_string(fmu, value_reference(fmu, "method"), b"\\xff")
    fmu.close()
    """
)


def test_processes_that_made_refused_calls_exit_cleanly(particle_unzipped):
    """Each wrong call, then free and exit: 10 processes, each exiting with 0 (no crash at exit)."""
    script = CHILD.format(root=str(ROOT), unzipdir=str(particle_unzipped))
    for _ in range(10):
        run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]


FATAL_CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {root!r})
    from fmpy.fmi1 import FMICallException
    from tests.fmu_driver import Driven

    fmu = Driven({unzipdir!r}, start_values={{"k": 50.0}})
    assert fmu.step(0.1)
    support = next(m for name, m in sys.modules.items() if name.endswith(".fmu_src.slave_support"))
    slave_class = next(m for name, m in sys.modules.items() if name.endswith(".fmu_src.particle_on_line")).ParticleOnLine
    terminate = support.SafeSlave.terminate

    def escaping(self):
        raise RuntimeError("an exception escaping a slave method")

    support.SafeSlave.terminate = escaping  # pythonfmu turns it into fmi2Fatal
    try:
        fmu.fmu.terminate()
        raise SystemExit("terminate did not go fatal")
    except FMICallException as error:
        assert error.status == 4, error.status
    support.SafeSlave.terminate = terminate
    try:
        fmu.fmu.getReal([0])
        raise SystemExit("a call after the fatal was forwarded")
    except FMICallException as error:
        assert error.status == 4, error.status
    references = sys.getrefcount(slave_class)
    fmu.fmu.freeInstance()
    assert sys.getrefcount(slave_class) == references, (references, sys.getrefcount(slave_class))
    again = Driven({unzipdir!r}, instance_name="again", start_values={{"k": 50.0}})
    assert again.step(0.1), again.refusals
    again.close()
    """
)


def test_after_a_fatal_nothing_is_released_twice_and_the_process_exits_cleanly(particle_unzipped):
    """pythonfmu releases a fatal instance's Python objects at the fatal and again when it is freed;
    the FMU's loader keeps the second release (and any later call) from reaching it."""
    script = FATAL_CHILD.format(root=str(ROOT), unzipdir=str(particle_unzipped))
    for _ in range(10):
        run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]



def test_a_refused_call_returns_error_with_logging_off_and_logs_only_what_the_host_asked_for(fmu):
    """The FMU's binary keeps pythonfmu's logging on to see each call's errors, and passes on to the host
    only what its fmi2SetDebugLogging asked for."""
    fmu.fmu.setDebugLogging(False, [])
    logged = len(fmu.messages)
    assert fmu.status(fmu.set, "x", 1.0) == FMI_ERROR and len(fmu.messages) == logged
    fmu.fmu.setDebugLogging(True, ["logStatusWarning"])
    assert fmu.status(fmu.set, "y", 1.0) == FMI_ERROR and len(fmu.messages) == logged
    fmu.fmu.setDebugLogging(True, ["logStatusError"])
    assert fmu.status(fmu.set, "vx", 1.0) == FMI_ERROR
    assert len(fmu.messages) == logged + 1 and "`vx`" in fmu.messages[-1].text

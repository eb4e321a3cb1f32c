"""Tier 1: the ParticleOnLine slave class in-process, and the build's bundling."""

import math
import zipfile

import pytest

import build_fmu
from fmu_src.particle_on_line import ParticleOnLine


def make_slave(**values):
    slave = ParticleOnLine(instance_name="test")
    for name, value in values.items():
        setattr(slave, name, value)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    return slave


def test_an_unexpected_exception_becomes_a_refusal_not_an_escape(monkeypatch):
    slave = make_slave(y0=1.0)

    def broken(*args, **kwargs):
        raise ZeroDivisionError("simulated bug")

    monkeypatch.setattr(slave, "advance", broken)
    assert slave.do_step(0.0, 0.1) is False
    assert "internal error ZeroDivisionError: simulated bug" in slave.log_queue[-1].msg


def test_an_exception_during_initialization_is_refused_at_the_first_step(monkeypatch):
    slave = ParticleOnLine(instance_name="test")
    monkeypatch.setattr(slave, "initialize", lambda: (_ for _ in ()).throw(RuntimeError("boom")))
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()  # must not raise
    assert slave.do_step(0.0, 0.1) is False
    assert "initialization refused" in slave.log_queue[-1].msg


def test_refusals_also_go_to_python_logging(caplog):
    slave = make_slave(k=-3.0)
    with caplog.at_level("ERROR", logger="stiffspring.fmu"):
        slave.do_step(0.0, 0.1)
    assert any("`k` must be >= 0, got -3.0" in record.getMessage() for record in caplog.records)


def test_model_description_has_units_and_initial_unknowns():
    root = ParticleOnLine(instance_name="test").to_xml()
    assert {u.get("name") for u in root.find("UnitDefinitions")} >= {"N/m", "s", "kg", "m", "N"}
    outputs = [u.get("index") for u in root.find("ModelStructure/Outputs")]
    initial = [u.get("index") for u in root.find("ModelStructure/InitialUnknowns")]
    assert outputs == initial and len(outputs) == 6


def test_bundle_rewrites_library_imports_to_the_bundled_copy(particle_fmu):
    with zipfile.ZipFile(particle_fmu) as archive:
        slave_sources = [archive.read(n).decode() for n in archive.namelist() if "/fmu_src/" in n and n.endswith(".py")]
        names = archive.namelist()
    digest = build_fmu.source_digest()
    assert f"resources/stiffspring_particleonline_{digest}/integrator/__init__.py" in names
    assert f"resources/particle_on_line_{digest}.py" in names
    assert slave_sources and not any("from integrator" in source for source in slave_sources)


@pytest.mark.parametrize("order", [1, 2])
def test_initial_outputs_are_the_initial_state(order):
    slave = make_slave(order=order, x0=0.25, y0=-0.5, vx0=1.0, vy0=2.0)
    assert (slave.x, slave.y, slave.constraint_error) == (0.25, -0.5, 0.5)


def fuzzed_calls():
    """Hypothesis: a sequence of FMI calls as a host could make them, valid and not."""
    from hypothesis import strategies as st

    values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 10**6), st.booleans(),
                       st.sampled_from(["implicit_euler", "explicit_euler", "rosenbrock", "nope", "", "chain:3",
                                        "cloth:2", "chain:\u00b2", "particle_on_line"]))
    call = st.one_of(
        st.tuples(st.just("set"), st.integers(0, 25), values),
        st.tuples(st.just("get"), st.integers(0, 25), st.sampled_from(["Real", "Integer", "String", "Boolean"])),
        st.tuples(st.just("step"), st.sampled_from([0.0, 0.01, 0.5, -1.0, math.nan]),
                  st.sampled_from([0.01, 0.1, 0.0, -0.1, math.inf, 1e300])),
        st.tuples(st.just("init"), st.just(None), st.just(None)),
        st.tuples(st.just("state"), st.just(None), st.booleans()),
    )
    return st.lists(call, max_size=25)


def run_calls(slave_class, calls) -> list[str]:
    """Make ``calls`` on a fresh instance as pythonfmu would; any escaping exception fails the test."""
    slave = slave_class(instance_name="fuzz")
    slave.setup_experiment(0.0)
    time = 0.0
    for kind, a, b in calls:
        if kind == "set":
            fmi_type = {bool: "Boolean", int: "Integer", float: "Real", str: "String"}[type(b)]
            getattr(slave, f"set_{fmi_type.lower()}")([a], [b])
        elif kind == "get":
            getattr(slave, f"get_{b.lower()}")([a])
        elif kind == "step":
            if slave.do_step(time + a, b):
                time += a + b
        elif kind == "init":
            slave.enter_initialization_mode()
            slave.exit_initialization_mode()
        else:
            state = slave._get_fmu_state()
            blob = slave._fmu_state_to_bytes(state)
            slave._set_fmu_state(slave._fmu_state_from_bytes(blob[: len(blob) // 2] if b else blob))
    return [message.msg for message in slave.log_queue]


@pytest.mark.parametrize("slave_class", ["ParticleOnLine", "MassSpring", "DragController"])
def test_fuzzed_call_sequences_never_escape_and_never_hit_an_internal_error(slave_class):
    from hypothesis import given, settings

    from fmu_src.drag_controller import DragController
    from fmu_src.mass_spring import MassSpring

    cls = {"ParticleOnLine": ParticleOnLine, "MassSpring": MassSpring, "DragController": DragController}[slave_class]

    @settings(max_examples=60, deadline=None, derandomize=True)
    @given(fuzzed_calls())
    def check(calls):
        messages = run_calls(cls, calls)
        assert not [m for m in messages if "internal error" in m], messages

    check()


@pytest.mark.parametrize("start, stop", [(math.inf, None), (math.nan, None), (-math.inf, None), (0.0, math.nan),
                                         (0.0, math.inf)])
def test_a_non_finite_start_or_stop_time_is_refused_and_no_step_follows(start, stop):
    """Issue 26: a start at inf or NaN was accepted, and a first step then taken from any point."""
    slave = ParticleOnLine(instance_name="test")
    slave.setup_experiment(start, stop, None)
    assert "fmi2SetupExperiment refused" in slave.log_queue[-1].msg and "not a finite time" in slave.log_queue[-1].msg
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()  # must not raise
    for point in (0.0, 1e300, start):
        assert slave.do_step(point, 0.1) is False
    assert "earlier call was refused" in slave.log_queue[-1].msg



@pytest.mark.parametrize("h", [1e-10, 1e-300])
def test_a_count_past_fmi2integer_reads_its_largest_value(h):
    """Issue 26: 1e10 closed-form substeps read 1 410 065 408 (wrapped), 1e300 left an OverflowError set."""
    slave = make_slave(h=h, y0=0.5)
    assert slave.do_step(0.0, 1.0), slave.log_queue[-1].msg
    assert slave.substeps == 2**31 - 1

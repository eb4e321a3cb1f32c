"""Tier 1: the ParticleOnLine slave class in-process, and the build's bundling."""

import zipfile

import pytest

import build_fmu
from fmu_src.particle_on_line import ParticleOnLine


def make_slave(**values):
    slave = ParticleOnLine(instance_name="test")
    for name, value in values.items():
        setattr(slave, name, value)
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

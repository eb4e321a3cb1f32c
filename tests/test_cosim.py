"""The dragged particle in real pipelines: libcosim (by hand, from OspSystemStructure.xml and
from the SSP), fmpy's SSP simulation, and a tiny master loop over fmpy's FMU2Slave."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.cosim import (
    CURSOR,
    PARTICLE,
    equilibrium,
    libcosim_execution,
    record_fmpy_master,
    record_libcosim,
    references,
)

ROOT = Path(__file__).resolve().parents[1]
SETTLE_STEPS = 500  # 5 s: both modes of the loop have decayed by e^-20 or more


@pytest.fixture(autouse=True, scope="module")
def quiet_libcosim():
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

    log_output_level(CosimLogLevel.WARNING)


def test_libcosim_particle_settles_where_spring_and_penalty_balance(fmu_dir):
    execution, indices, _ = libcosim_execution(fmu_dir)
    final = record_libcosim(execution, steps=SETTLE_STEPS, indices=indices)[-1]
    x_eq, y_eq = equilibrium()
    assert (x_eq, y_eq) == (1.0, pytest.approx(0.1))
    np.testing.assert_allclose(final[:2], [x_eq, y_eq], atol=1e-9)


def test_fmpy_master_loop_gives_the_libcosim_numbers(fmu_dir, particle_unzipped, drag_unzipped):
    execution, indices, _ = libcosim_execution(fmu_dir)
    libcosim = record_libcosim(execution, steps=150, indices=indices)
    master = record_fmpy_master(particle_unzipped, drag_unzipped, steps=150)
    np.testing.assert_array_equal(master, libcosim)


def test_particle_follows_a_circling_cursor_in_both_masters(fmu_dir, particle_unzipped, drag_unzipped):
    cursor = dict(CURSOR, path="circle", target_x=0.0, target_y=0.0, radius=0.4, speed=0.8)
    execution, indices, _ = libcosim_execution(fmu_dir, cursor=cursor)
    libcosim = record_libcosim(execution, steps=300, indices=indices)
    master = record_fmpy_master(particle_unzipped, drag_unzipped, cursor=cursor, steps=300)
    np.testing.assert_array_equal(master, libcosim)
    # x is free: after the transient it circles with the cursor's radius (within the lag of the spring)
    assert 0.25 < np.max(np.abs(libcosim[150:, 0])) < 0.45


def copy_pipeline(fmu_dir, tmp_path) -> Path:
    (tmp_path / "dist").mkdir()
    for fmu in ("ParticleOnLine.fmu", "DragController.fmu"):
        shutil.copy(fmu_dir / fmu, tmp_path / "dist" / fmu)
    shutil.copytree(ROOT / "pipelines", tmp_path / "pipelines")
    return tmp_path / "pipelines"


def test_osp_system_structure_runs_the_same_pipeline(fmu_dir, tmp_path):
    from libcosimpy.CosimExecution import CosimExecution

    pipelines = copy_pipeline(fmu_dir, tmp_path)
    from_file = CosimExecution.from_osp_config_file(str(pipelines / "OspSystemStructure.xml"))
    by_hand, indices, _ = libcosim_execution(fmu_dir)
    np.testing.assert_array_equal(record_libcosim(from_file, steps=100), record_libcosim(by_hand, steps=100, indices=indices))


def test_ssp_runs_the_same_pipeline_in_libcosim(fmu_dir):
    from libcosimpy.CosimExecution import CosimExecution

    from_ssp = CosimExecution.from_ssp_file(str(fmu_dir / "DraggedParticle.ssp"), step_size=round(0.01 * 1e9))
    by_hand, indices, _ = libcosim_execution(fmu_dir)
    np.testing.assert_array_equal(record_libcosim(from_ssp, steps=100), record_libcosim(by_hand, steps=100, indices=indices))


def ssd_parameter_set(ssp):
    """The SSD's component parameter bindings as one system-level parameter set.

    fmpy's ``simulate_ssp`` reads bindings but applies only the ``parameter_set``
    it is given (fmpy 0.3.32), so docs/pipelines.md shows this conversion.
    """
    from fmpy.ssp.ssd import Parameter, ParameterSet, find_components, read_ssd

    parameters = ParameterSet(name="bindings")
    for component in find_components(read_ssd(str(ssp)).system):
        for binding in component.parameterBindings:
            for parameter_set in binding.parameterValues:
                for p in parameter_set.parameters:
                    parameters.parameters.append(Parameter(name=f"{component.name}.{p.name}", type=p.type, value=p.value))
    return parameters


def test_ssp_runs_in_fmpy_and_settles_at_the_equilibrium(fmu_dir):
    from fmpy.ssp.simulation import simulate_ssp

    ssp = fmu_dir / "DraggedParticle.ssp"
    result = simulate_ssp(str(ssp), stop_time=5.0, step_size=0.01, parameter_set=ssd_parameter_set(ssp))
    np.testing.assert_allclose([result["particle.x"][-1], result["particle.y"][-1]], equilibrium(), atol=1e-9)


ECOS_RUN = """
import ctypes, sys
from pathlib import Path
# ecospy's library needs tbb's, which pip puts in the environment's lib/ (ecos asks for it on
# LD_LIBRARY_PATH); loaded first, globally, it is found by its name.
ctypes.CDLL(str(Path(sys.prefix) / "lib" / "libtbb.so.12"), mode=ctypes.RTLD_GLOBAL)
from ecospy import EcosSimulation
with EcosSimulation(ssp_path=sys.argv[1], step_size=0.01) as simulation:
    assert simulation.init(parameter_set=sys.argv[2])
    simulation.step_until(5.0)
    print(simulation.get_real("particle::x"), simulation.get_real("particle::y"))
"""


def test_ssp_runs_in_ecos_with_its_one_parameter_set_and_settles_at_the_equilibrium(fmu_dir):
    """ecos applies one named parameter set: both components' bindings share the name initialValues."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", ECOS_RUN, str(fmu_dir / "DraggedParticle.ssp"), "initialValues"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    np.testing.assert_allclose([float(v) for v in run.stdout.split()], equilibrium(), atol=1e-9)


def test_ssp_and_osp_files_describe_the_same_parameters(fmu_dir):
    import xml.etree.ElementTree as ET

    osp = ET.parse(ROOT / "pipelines" / "OspSystemStructure.xml").getroot()
    ns = {"osp": "http://opensimulationplatform.com/MSMI/OSPSystemStructure"}
    osp_values = {
        (sim.get("name"), iv.get("variable")): float(iv[0].get("value"))
        for sim in osp.iterfind("osp:Simulators/osp:Simulator", ns)
        for iv in sim.iterfind("osp:InitialValues/osp:InitialValue", ns)
    }
    ssd_values = {tuple(p.name.split(".", 1)): float(p.value) for p in ssd_parameter_set(fmu_dir / "DraggedParticle.ssp").parameters}
    assert osp_values == ssd_values == {("particle", k): float(v) for k, v in PARTICLE.items()} | {
        ("cursor", k): float(v) for k, v in CURSOR.items()}


# -- failures inside a pipeline ------------------------------------------
def test_a_refused_fmu_fails_the_libcosim_step_with_our_message(fmu_dir, caplog):
    from libcosimpy._internal import get_last_error_message
    from libcosimpy.CosimObserver import CosimObserver

    execution, indices, refs = libcosim_execution(fmu_dir, particle=dict(PARTICLE, k=-1.0))
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    with caplog.at_level("ERROR", logger="stiffspring.fmu"):
        assert execution.simulate_until(round(0.5 * 1e9)) is False
    assert "particle" in get_last_error_message()
    assert any("`k` must be >= 0, got -1.0" in r.getMessage() for r in caplog.records)
    # the other FMU and the master are still usable
    assert observer.last_real_values(indices["cursor"], [refs["cursor"]["fx"]]) == [pytest.approx(50.0)]


def test_a_bad_value_mid_run_stops_libcosim_and_a_new_execution_still_runs(fmu_dir, caplog):
    from libcosimpy.CosimManipulator import CosimManipulator

    execution, indices, refs = libcosim_execution(fmu_dir)
    manipulator = CosimManipulator.create_override()
    execution.add_manipulator(manipulator)
    assert execution.simulate_until(round(0.2 * 1e9))
    manipulator.slave_real_values(indices["particle"], [refs["particle"]["k"]], [float("nan")])
    with caplog.at_level("ERROR", logger="stiffspring.fmu"):
        assert execution.simulate_until(round(0.5 * 1e9)) is False
    assert any("`k` must be finite, got nan" in r.getMessage() for r in caplog.records)

    again, again_indices, _ = libcosim_execution(fmu_dir)
    final = record_libcosim(again, steps=SETTLE_STEPS, indices=again_indices)[-1]
    np.testing.assert_allclose(final[:2], equilibrium(), atol=1e-9)


def test_libcosim_sees_the_variables_by_name(fmu_dir):
    execution, indices, _ = libcosim_execution(fmu_dir)
    assert set(references(execution, indices["cursor"])) >= {"kc", "cc", "path", "x", "y", "vx", "vy", "fx", "fy"}

"""The tethered load (issue 23): CraneTip moves the top of the exported tether and reads its pull back, in
libcosim (VariableGroupConnections over the OSP-IS descriptions), fmpy's SSP master and ecos, which agree;
and the load follows the one-scene reference with the top prescribed, at second order in the step."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fmu_src.crane_tip import CraneTip, tip_motion
from fmu_src.scene_fmu import scene_slave
from integrator import MassSpringSystem, execute, load_scene, make_method
from integrator.model.ports import driven
from integrator.stepping.execute import plan_interval
from tests.conftest import PIPELINES, TETHER_SCENE
from tests.cosim import NS
from tests.fmu_driver import Driven
from tests.helpers import initialized

STEP = 0.02  # the pipelines' communication step
#: The tether's weight below its top, N: 19 particles of 0.5 kg and the 50 kg load.
TETHER_WEIGHT = (19 * 0.5 + 50.0) * 9.81
STEPS = 150  # 3 s: the slew's first part, the load swinging
#: The crane's path as the pipelines set it.
CRANE = dict(radius=10.0, slew_angle=0.5, slew_time=4.0, heave=0.5, heave_period=6.0)
TETHER = dict(h=1e-3)
MOTION = ("x", "y", "z", "vx", "vy", "vz")
#: What every host records after each step: the load's position, the tether's mean pull, the crane's impulse.
RECORDED = {"tether": ("load.x", "load.y", "load.z", "top.fx", "top.fy", "top.fz"),
            "crane": ("impulse_x", "impulse_y", "impulse_z")}


def master_loop(crane, tether, steps, step=STEP, get=None, put=None):
    """The pipelines' coupling by hand (every output of step n feeds step n + 1, as libcosim's fixed step)."""
    rows, t = [], 0.0
    for _ in range(steps):
        motion = [get(crane, f"tip.{q}") for q in MOTION]
        pull = [get(tether, f"top.f{axis}") for axis in "xyz"]
        for q, value in zip(MOTION, motion):
            put(tether, f"top.{q}", value)
        for axis, value in zip("xyz", pull):
            put(crane, f"tip.f{axis}", value)
        assert crane_step(crane, t, step) and crane_step(tether, t, step)
        t += step
        rows.append([get(tether, name) for name in RECORDED["tether"]] + [get(crane, name) for name in RECORDED["crane"]])
    return np.array(rows)


def crane_step(slave, t, step):
    return slave.step(step) if isinstance(slave, Driven) else slave.do_step(t, step)


def fmpy_loop(crane_unzipped, tether_unzipped, steps=STEPS):
    crane = Driven(crane_unzipped, instance_name="crane", start_values=CRANE)
    tether = Driven(tether_unzipped, instance_name="tether", start_values=TETHER)
    try:
        return master_loop(crane, tether, steps, get=lambda s, n: s.get(n), put=lambda s, n, v: s.set(n, v))
    finally:
        crane.close()
        tether.close()


@pytest.fixture(scope="module")
def by_hand(crane_unzipped, tether_unzipped):
    return fmpy_loop(crane_unzipped, tether_unzipped)


def copy_pipeline(fmu_dir, tmp_path) -> Path:
    """The pipelines folder beside a dist/ holding the FMUs and their OSP-IS descriptions."""
    (tmp_path / "dist").mkdir()
    for name in ("CraneTip", "Tether"):
        shutil.copy(fmu_dir / f"{name}.fmu", tmp_path / "dist")
        shutil.copy(fmu_dir / f"{name}_OspModelDescription.xml", tmp_path / "dist")
    shutil.copytree(PIPELINES, tmp_path / "pipelines")
    return tmp_path / "pipelines"


def record_libcosim(execution, steps=STEPS):
    from libcosimpy.CosimObserver import CosimObserver

    indices = {name: execution.slave_index_from_instance_name(name) for name in RECORDED}
    refs = {name: {v.name.decode(): v.reference for v in execution.slave_variables(index)}
            for name, index in indices.items()}
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    rows = []
    for _ in range(steps):
        assert execution.step(1), "libcosim step failed"
        rows.append([value for name, variables in RECORDED.items()
                     for value in observer.last_real_values(indices[name], [refs[name][v] for v in variables])])
    return np.array(rows)


def test_libcosim_runs_the_pipeline_from_variable_group_connections(fmu_dir, tmp_path, by_hand):
    from libcosimpy.CosimExecution import CosimExecution

    pipelines = copy_pipeline(fmu_dir, tmp_path)
    execution = CosimExecution.from_osp_config_file(str(pipelines / "OspSystemStructure_TetheredLoad.xml"))
    np.testing.assert_allclose(record_libcosim(execution), by_hand, rtol=1e-12, atol=1e-12)


def test_libcosim_runs_the_pipeline_from_the_ssp(fmu_dir, by_hand):
    from libcosimpy.CosimExecution import CosimExecution

    execution = CosimExecution.from_ssp_file(str(fmu_dir / "TetheredLoad.ssp"), step_size=round(STEP * NS))
    np.testing.assert_allclose(record_libcosim(execution), by_hand, rtol=1e-12, atol=1e-12)


def test_fmpy_runs_the_pipeline_from_the_ssp(fmu_dir, by_hand):
    from fmpy.ssp.simulation import simulate_ssp

    from tests.test_cosim import ssd_parameter_set

    ssp = fmu_dir / "TetheredLoad.ssp"
    result = simulate_ssp(str(ssp), stop_time=STEPS * STEP, step_size=STEP, parameter_set=ssd_parameter_set(ssp))
    # (fmpy names a variable by its component; its row k >= 1 holds the values after step k + 1, as
    # by_hand's row k: its master steps once before it records)
    found = np.column_stack([result[f"{component}.{name}"] for component, names in RECORDED.items()
                             for name in names])[1:]
    expected = by_hand[1:1 + found.shape[0]].copy()
    assert found.shape[0] >= STEPS - 2
    # fmpy's master passes no output on before the first step: the crane's first input is its start
    # value 0, not the tether's pull at rest, so its impulse lacks that one step of the tether's weight
    expected[:, 8] += STEP * TETHER_WEIGHT
    np.testing.assert_allclose(found, expected, rtol=1e-12, atol=1e-12)


ECOS_RUN = """
import ctypes, sys
from pathlib import Path
ctypes.CDLL(str(Path(sys.prefix) / "lib" / "libtbb.so.12"), mode=ctypes.RTLD_GLOBAL)
from ecospy import EcosSimulation
with EcosSimulation(ssp_path=sys.argv[1], step_size=float(sys.argv[2])) as simulation:
    assert simulation.init(parameter_set="initialValues")
    simulation.step_until(float(sys.argv[3]))
    print(" ".join(repr(simulation.get_real(name)) for name in sys.argv[4:]))
"""


def test_ecos_runs_the_pipeline_from_the_ssp(fmu_dir, by_hand):
    names = [f"{component}::{name}" for component, variables in RECORDED.items() for name in variables]
    # (ecos steps while its time, a running sum of steps, is below the end: half a step past it ends at STEPS)
    run = subprocess.run([sys.executable, "-c", ECOS_RUN, str(fmu_dir / "TetheredLoad.ssp"), str(STEP),
                          str((STEPS + 0.5) * STEP), *names], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    np.testing.assert_allclose([float(value) for value in run.stdout.split()], by_hand[-1], rtol=1e-12, atol=1e-12)


def test_the_tether_top_follows_the_crane(by_hand):
    assert np.abs(by_hand[-1, 1]) > 0.1  # (the load has swung sideways with the slew)
    assert by_hand[-1, 5] < -500  # (and the tether pulls the crane down with about its weight)


# -- the one-scene reference -----------------------------------------------------

def one_scene_reference(t_end, h, every):
    """The tether alone, its top prescribed on the crane's exact path at every step of ``h``: the load's
    position at every ``every`` seconds."""
    setup = load_scene(str(TETHER_SCENE))
    system = MassSpringSystem(setup.scene)
    state, method, dynamics = system.initial_state(setup.positions), make_method("implicit_euler"), system.bind()
    loads, stride = [], round(every / h)
    for k in range(round(t_end / h)):
        position, velocity = tip_motion(k * h, x0=0.0, y0=0.0, z0=0.0, **CRANE)
        start = driven(system, state, [position], [velocity])
        state = execute(plan_interval(dynamics, start, method, h, h), dynamics, start, method, h).state
        if (k + 1) % stride == 0:
            loads.append(state.x[-3:].copy())
    return np.array(loads)


def coupled_loads(step, t_end, h, every):
    """The pipeline in-process at communication step ``step``: the load's position every ``every`` seconds."""
    crane = initialized(CraneTip, **CRANE)
    tether = initialized(scene_slave("Tether", TETHER_SCENE), h=h)
    rows = master_loop(crane, tether, round(t_end / step), step=step, get=lambda s, n: s.__dict__[n],
                       put=lambda s, n, v: s.__dict__.__setitem__(n, v))
    return rows[round(every / step) - 1::round(every / step), :3]


def test_the_load_follows_the_one_scene_reference_at_second_order():
    """The position is reset to the driver's at every step and the velocity held: the top is off the path
    by O(H^2) within a step and on it at every communication point, so the load is off by O(H^2)."""
    t_end, h, every = 4.0, 2.5e-4, 0.08
    reference = one_scene_reference(t_end, h, every)
    steps = np.array([0.08, 0.04, 0.02])
    errors = np.array([np.abs(coupled_loads(step, t_end, h, every) - reference).max() for step in steps])
    order = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert 1.8 < order < 2.2, (errors, order)
    assert errors[-1] < 5e-4  # (m: the load swings by about a metre)

"""Lifecycle robustness: many interleaved instances, two FMUs in one process, repeated
instantiation with flat memory, clean host exit, and an all-OK FMI call log."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from fmpy import simulate_fmu

import integrator as lib
from tests.fmu_driver import Driven

STEPS = [0.02] * 10


def solo_particle(params, sizes):
    """The library's trajectory for a ParticleOnLine instance with these start values."""
    system = lib.MassSpringSystem(lib.particle_on_line_scene(k=params["k"], m=params.get("m", 1.0), c=params.get("c", 0.0)))
    state = lib.SecondOrderState(np.array([0.0, params["y0"]]), np.zeros(2))
    ys = []
    for size in sizes:
        state = lib.advance(system.bind((params["fx"], 0.0)), state, lib.make_method(params["method"]), size, params["h"]).state
        ys.append(state.x[1])
    return ys


def test_many_interleaved_instances_do_not_affect_each_other(particle_unzipped, drag_unzipped):
    methods = ["implicit_euler", "symplectic_euler", "implicit_euler_newton", "explicit_euler"]
    particles = [dict(order=2, k=100.0 * (i + 1), h=1e-3 * (1 + i % 3), y0=0.1 * i, fx=float(i), method=methods[i % 4])
                 for i in range(8)]
    cursors = [dict(kc=10.0 * (j + 1), cc=1.0, path=["point", "line", "circle"][j % 3], x=0.1 * j) for j in range(4)]
    p_fmus = [Driven(particle_unzipped, instance_name=f"p{i}", start_values=p) for i, p in enumerate(particles)]
    c_fmus = [Driven(drag_unzipped, instance_name=f"c{j}", start_values=c) for j, c in enumerate(cursors)]
    try:
        ys = [[] for _ in p_fmus]
        forces = [[] for _ in c_fmus]
        for size in STEPS:  # round-robin, one step each
            for i, fmu in enumerate(p_fmus):
                assert fmu.step(size)
                ys[i].append(fmu.get("y"))
            for j, fmu in enumerate(c_fmus):
                assert fmu.step(size)
                forces[j].append(fmu.get("fx"))
        for i, params in enumerate(particles):
            np.testing.assert_allclose(ys[i], solo_particle(params, STEPS), rtol=1e-13, atol=1e-15)
        for j, params in enumerate(cursors):
            solo = Driven(drag_unzipped, instance_name=f"solo{j}", start_values=params)
            try:
                assert forces[j] == [solo.step(size) and solo.get("fx") for size in STEPS]
            finally:
                solo.close()
    finally:
        for fmu in p_fmus + c_fmus:
            fmu.close()


def run_python(code: str, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=timeout)


def test_two_fmus_of_this_project_load_in_one_process_without_running_each_others_code(particle_fmu, drag_fmu):
    # A fresh process, the controller loaded first; fmpy deletes each FMU's folder after
    # its run, so a shared bundle name would make the second FMU's import fail.
    completed = run_python(f"""
        from fmpy import simulate_fmu
        c = simulate_fmu({str(drag_fmu)!r}, stop_time=0.1, output_interval=0.1,
                         start_values={{"kc": 10.0, "cc": 0.0, "target_x": 2.0, "target_y": 0.0, "x": 0.5}})
        p = simulate_fmu({str(particle_fmu)!r}, stop_time=1.0, output_interval=0.1,
                         start_values={{"k": 1.0, "h": 0.1, "y0": 1.0, "method": "explicit_euler"}})
        c2 = simulate_fmu({str(drag_fmu)!r}, stop_time=0.1, output_interval=0.1, start_values={{"kc": 3.0, "x": 1.0}})
        assert c.dtype.names == ("time", "fx", "fy", "cursor_x", "cursor_y"), c.dtype.names
        assert p.dtype.names[1:] == ("x", "y", "vx", "vy", "constraint_error", "substeps"), p.dtype.names
        assert c["fx"][-1] == 10.0 * (2.0 - 0.5), c["fx"]
        assert abs(p["y"][-1] - 0.9 ** 10) < 1e-15, p["y"]
        assert c2["fx"][-1] == 3.0 * (1.0 - 1.0), c2["fx"]
        print("ok")
    """)
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.strip() == "ok"


def test_the_host_process_exits_cleanly_after_running_the_fmus(particle_fmu, drag_fmu):
    # pythonfmu 0.7.0 released a freed interpreter guard at exit, which aborted about 5%
    # of host processes ("corrupted double-linked list"); each run here loads 4 copies.
    script = f"""
        from fmpy import simulate_fmu
        for _ in range(2):
            simulate_fmu({str(particle_fmu)!r}, stop_time=0.01)
            simulate_fmu({str(drag_fmu)!r}, stop_time=0.01)
    """
    failures = [c.returncode for c in (run_python(script) for _ in range(12)) if c.returncode != 0]
    assert failures == []


RSS_SCRIPT = """
    import gc, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    unzipdir = extract(sys.argv[1])
    description = read_model_description(unzipdir)

    def rss_mb():
        gc.collect()
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * 4096 / 2**20

    def cycle(i):
        fmu = FMU2Slave(guid=description.guid, unzipDirectory=unzipdir,
                        modelIdentifier=description.coSimulation.modelIdentifier, instanceName=f"cycle{i}")
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
        fmu.terminate()
        fmu.freeInstance()

    for i in range(100):  # warm-up: imports, caches, allocator pools
        cycle(i)
    before = rss_mb()
    for i in range(1000):
        cycle(100 + i)
    print(rss_mb() - before)
"""

#: RSS growth allowed over 1000 cycles. pythonfmu 0.7.0's loader itself leaks about
#: 1.2 kB per instantiation (measured: 0.6 MB per 500 cycles); a leaked slave instance
#: (its variables, arrays and log queue) would add tens of kB per cycle.
RSS_GROWTH_LIMIT_MB = 4.0


@pytest.mark.parametrize("fmu_name", ["ParticleOnLine", "DragController"])
def test_1000_lifecycles_leave_memory_flat(fmu_dir, fmu_name):
    completed = subprocess.run([sys.executable, "-c", textwrap.dedent(RSS_SCRIPT), str(fmu_dir / f"{fmu_name}.fmu")],
                               capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr
    growth = float(completed.stdout.strip())
    print(f"{fmu_name}: RSS growth over 1000 cycles {growth:.2f} MB")
    assert growth < RSS_GROWTH_LIMIT_MB


def test_a_normal_run_logs_only_ok_fmi_calls(particle_fmu):
    calls = []
    simulate_fmu(str(particle_fmu), stop_time=0.05, output_interval=0.01,
                 start_values={"k": 50.0, "fy": 1.0, "method": "implicit_euler_newton"}, fmi_call_logger=calls.append)
    assert sum(call.startswith("fmi2DoStep") for call in calls) == 5
    assert any(call.startswith("fmi2SetString") for call in calls)  # the start values were set too
    # fmi2Instantiate returns the instance pointer, fmi2FreeInstance nothing; every other call a status
    statuses = {call.split("(", 1)[0]: [] for call in calls}
    for call in calls:
        if "->" in call and not call.startswith("fmi2Instantiate"):
            statuses[call.split("(", 1)[0]].append(call.rsplit("->", 1)[1].strip())
    assert {name: set(found) for name, found in statuses.items() if found} == {
        name: {"OK"} for name, found in statuses.items() if found}
    assert not calls[0].endswith("-> 0x0")  # instantiation succeeded


def test_a_later_run_in_one_process_needs_no_module_from_a_deleted_fmu_folder(fmu_dir):
    # fmpy deletes each run's folder; the second run takes code paths (the compiled
    # assembly) the first did not, so every bundled module must already be imported.
    fmu = str(fmu_dir / "MassSpring.fmu")
    completed = run_python(f"""
        from fmpy import simulate_fmu
        simulate_fmu({fmu!r}, stop_time=0.01, start_values={{"scene": "chain:5"}})
        result = simulate_fmu({fmu!r}, stop_time=1 / 60, output_interval=1 / 60,
                              start_values={{"scene": "cloth:40", "h": 1 / 60}})
        assert result["time"][-1] > 0.016, result
        print("ok")
    """)
    assert completed.returncode == 0 and completed.stdout.strip() == "ok", completed.stderr[-2000:]


def test_a_host_python_without_a_dependency_is_told_which_and_how_to_install_it(particle_fmu):
    """Issue 26: from a venv with only fmpy, instantiate failed with a bare `No module named 'scipy'`."""
    script = textwrap.dedent(f"""
        import sys
        sys.modules["scipy"] = None  # (a host environment without scipy)
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        unzipped = extract({str(particle_fmu)!r})
        description = read_model_description(unzipped)
        fmu = FMU2Slave(guid=description.guid, unzipDirectory=unzipped,
                        modelIdentifier=description.coSimulation.modelIdentifier, instanceName="bare")
        try:
            fmu.instantiate()
        except Exception as error:
            print("refused:", error)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    said = done.stdout + done.stderr
    assert "refused:" in said, said
    assert "lacks the package 'scipy'" in said and "the host's Python needs stiffspring's dependencies" in said
    assert f"{sys.executable} -m pip install" in said and "'scipy>=1.12'" in said


def test_the_fmus_runtime_requirements_are_the_projects_dependencies():
    import tomllib
    from pathlib import Path

    from stiffspring.build import RUNTIME_REQUIREMENTS

    pyproject = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert set(RUNTIME_REQUIREMENTS) <= set(pyproject["project"]["dependencies"])

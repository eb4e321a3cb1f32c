"""Native hosts: a C program with no Python in it loads each FMU, as fmusim or OMSimulator's binary do.

``tests/native_host.c`` is compiled with the system compiler and ``dlopen``s the
FMU's ``binaries/linux64/<model>.so`` with ``RTLD_LOCAL``, from a folder outside
the checkout, with a cleared environment (``env -i``): only what build_fmu.py
recorded in the FMU lets it find Python (native/python_loader.c). The same calls
made from this Python process (fmpy's FMU2Slave) are the reference.
"""

from __future__ import annotations

import os
import shutil
import signal
import site
import subprocess
import sys
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

import build_fmu

ROOT = Path(__file__).resolve().parents[1]
HOST_SOURCE = ROOT / "tests" / "native_host.c"
RUNS = 10  # host processes per FMU
LOADS_PER_RUN = 2  # each process opens and closes the FMU's library twice, as a tool running it twice does
INSTANCES_PER_LOAD = 2  # instantiated, run and freed one after the other

#: FMU -> (start values, outputs read at the end, stop time, communication step).
CASES = {
    "ParticleOnLine": ({"k": 1e6, "fy": 1e3}, ["x", "y"], 1.0, 0.01),
    "MassSpring": ({"scene": "chain:10", "fx": 1.0}, ["x", "y", "z"], 1.0, 0.01),
    "DragController": (
        {"path": "circle", "radius": 0.5, "speed": 1.0, "x": 0.1, "vy": 0.2},
        ["fx", "fy", "cursor_x", "cursor_y"],
        1.0,
        0.01,
    ),
}


@pytest.fixture(scope="module")
def compiler() -> str:
    found = build_fmu.c_compiler()
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("CI has no C compiler ($CC, cc, gcc or clang): the native-host tests must run there")
        pytest.skip("no C compiler ($CC, cc, gcc or clang) to build the native host and the FMUs' loader")
    return found


@pytest.fixture(scope="module")
def native_host(compiler, tmp_path_factory) -> Path:
    host = tmp_path_factory.mktemp("native_host") / "native_host"
    subprocess.run(
        [compiler, "-O1", "-Wall", "-Werror", f"-I{build_fmu.FMI2_HEADERS}", str(HOST_SOURCE), "-o", str(host), "-ldl"],
        check=True,
    )
    return host


@pytest.fixture(scope="module")
def outside_checkout(fmu_dir, compiler, tmp_path_factory) -> dict[str, Path]:
    """Each FMU extracted once into a folder that is not under the checkout."""
    folders = {}
    for name in CASES:
        folder = Path(extract(str(fmu_dir / f"{name}.fmu"), unzipdir=str(tmp_path_factory.mktemp(f"native_{name}"))))
        assert not folder.resolve().is_relative_to(ROOT)
        folders[name] = folder
    return folders


def host_arguments(unzipdir: Path, name: str, loads: int, instances: int) -> list[str]:
    """The native host's command line for CASES[name]: start values and outputs by value reference."""
    start_values, outputs, stop, step = CASES[name]
    description = read_model_description(str(unzipdir))
    variables = {v.name: v for v in description.modelVariables}
    kinds = {"Real": "r", "Integer": "i", "String": "s"}
    arguments = [str(unzipdir), description.coSimulation.modelIdentifier, description.guid, repr(stop), repr(step)]
    arguments += [str(loads), str(instances)]
    arguments += [f"{kinds[variables[n].type]}:{variables[n].valueReference}={v}" for n, v in start_values.items()]
    arguments += [f"o:{variables[n].valueReference}" for n in outputs]
    return arguments


def run_native(host: Path, unzipdir: Path, name: str, *, env=None, loads=LOADS_PER_RUN, instances=INSTANCES_PER_LOAD):
    """The host run with ``env`` as its whole environment (empty: ``env -i``)."""
    return subprocess.run(
        [str(host), *host_arguments(unzipdir, name, loads, instances)],
        env={} if env is None else env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def native_outputs(stdout: str) -> list[dict[int, float]]:
    """Per instance, value reference -> value, from the host's "instance N vr VR = VALUE" lines."""
    instances: dict[int, dict[int, float]] = {}
    for line in stdout.splitlines():
        if line.endswith(" stepping"):
            continue
        _, instance, _, vr, _, value = line.split()
        instances.setdefault(int(instance), {})[int(vr)] = float(value)
    return [instances[n] for n in sorted(instances)]


def instantiated_in_python(unzipdir: Path, instance_name: str) -> FMU2Slave:
    """The FMU instantiated in this Python process through fmpy."""
    description = read_model_description(str(unzipdir))
    fmu = FMU2Slave(
        guid=description.guid,
        unzipDirectory=str(unzipdir),
        modelIdentifier=description.coSimulation.modelIdentifier,
        instanceName=instance_name,
    )
    fmu.instantiate()
    return fmu


def python_outputs(unzipdir: Path, name: str) -> dict[int, float]:
    """The host's calls made from this Python process: value reference -> value."""
    start_values, outputs, stop, step = CASES[name]
    variables = {v.name: v for v in read_model_description(str(unzipdir)).modelVariables}
    fmu = instantiated_in_python(unzipdir, "python_host")
    for variable_name, value in start_values.items():
        variable = variables[variable_name]
        setter = fmu.setString if variable.type == "String" else fmu.setReal
        setter([variable.valueReference], [value])
    fmu.setupExperiment(startTime=0.0, stopTime=stop)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    for k in range(round(stop / step)):
        fmu.doStep(currentCommunicationPoint=k * step, communicationStepSize=step)
    references = [variables[n].valueReference for n in outputs]
    values = dict(zip(references, fmu.getReal(references)))
    fmu.terminate()
    fmu.freeInstance()
    return values


@pytest.fixture(scope="module")
def native_runs(native_host, outside_checkout) -> dict[str, list[subprocess.CompletedProcess]]:
    """RUNS host processes per FMU, each with a cleared environment."""
    return {name: [run_native(native_host, outside_checkout[name], name) for _ in range(RUNS)] for name in CASES}


@pytest.mark.parametrize("name", CASES)
def test_every_native_run_frees_its_instances_and_exits_cleanly(native_runs, name):
    for run in native_runs[name]:
        assert run.returncode == 0, run.stderr
        assert len(native_outputs(run.stdout)) == LOADS_PER_RUN * INSTANCES_PER_LOAD


@pytest.mark.parametrize("name", CASES)
def test_native_host_computes_what_the_python_host_computes(native_runs, outside_checkout, name):
    expected = python_outputs(outside_checkout[name], name)
    for run in native_runs[name]:
        for outputs in native_outputs(run.stdout):
            assert outputs == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_particle_in_native_host_settles_at_the_static_deflection(native_runs, outside_checkout):
    """A stiff spring k under a constant force fy: y = fy / k once the implicit steps damp the transient."""
    start_values = CASES["ParticleOnLine"][0]
    description = read_model_description(str(outside_checkout["ParticleOnLine"]))
    y = next(v.valueReference for v in description.modelVariables if v.name == "y")
    outputs = native_outputs(native_runs["ParticleOnLine"][0].stdout)[0]
    assert outputs[y] == pytest.approx(start_values["fy"] / start_values["k"], rel=1e-9)


def copy_with_recorded_python(unzipdir: Path, destination: Path, **recorded: str) -> Path:
    """A copy of an extracted FMU whose stiffspring-python.cfg has ``recorded`` keys replaced (None: no file)."""
    copy = Path(shutil.copytree(unzipdir, destination))
    config = copy / build_fmu.PYTHON_CONFIG
    values = dict(line.split("=", 1) for line in config.read_text().splitlines())
    values.update(recorded)
    config.write_text("".join(f"{key}={value}\n" for key, value in values.items()))
    return copy


def marking_site_folder(folder: Path, marker: Path) -> Path:
    """A folder whose sitecustomize.py (run by Python's start on every folder of its path) writes ``marker``
    and adds this environment's site-packages, so the slave still finds numpy and scipy."""
    folder.mkdir(parents=True)
    (folder / "sitecustomize.py").write_text(
        "import site\n"
        f"for folder in {site.getsitepackages()!r}:\n"
        "    site.addsitedir(folder)\n"
        f"open({str(marker)!r}, 'w').write('started here')\n"
    )
    return folder


def test_host_pythonhome_and_pythonpath_win_over_the_recorded_ones(native_host, outside_checkout, tmp_path):
    broken = copy_with_recorded_python(
        outside_checkout["ParticleOnLine"], tmp_path / "fmu", home="/nonexistent", path="/nonexistent"
    )
    marker = tmp_path / "marker"
    env = {"PYTHONHOME": build_fmu.recorded_python()["home"],
           "PYTHONPATH": str(marking_site_folder(tmp_path / "host_path", marker))}
    run = run_native(native_host, broken, "ParticleOnLine", env=env, loads=1, instances=1)
    assert run.returncode == 0, run.stderr
    assert marker.exists()


def test_host_virtual_env_wins_over_the_recorded_site_packages(native_host, outside_checkout, tmp_path):
    broken = copy_with_recorded_python(outside_checkout["ParticleOnLine"], tmp_path / "fmu", path="/nonexistent")
    marker, virtual_env = tmp_path / "marker", tmp_path / "venv"
    version = f"{sys.version_info.major}.{sys.version_info.minor}"
    marking_site_folder(virtual_env / "lib" / f"python{version}" / "site-packages", marker)
    run = run_native(native_host, broken, "ParticleOnLine", env={"VIRTUAL_ENV": str(virtual_env)}, loads=1, instances=1)
    assert run.returncode == 0, run.stderr
    assert marker.exists()


def test_recorded_site_packages_are_the_default(native_host, outside_checkout, tmp_path):
    marker = tmp_path / "marker"
    folder = marking_site_folder(tmp_path / "recorded", marker)
    copy = copy_with_recorded_python(outside_checkout["ParticleOnLine"], tmp_path / "fmu", path=str(folder))
    run = run_native(native_host, copy, "ParticleOnLine", loads=1, instances=1)
    assert run.returncode == 0, run.stderr
    assert marker.exists()


def test_recorded_site_packages_that_are_gone_are_refused_naming_them(native_host, outside_checkout, tmp_path):
    """Issue 26: with the project's venv moved, Python started on its own site-packages, where cloth:60 then
    failed at its first step ("internal error ModuleNotFoundError: No module named 'numba'")."""
    gone = tmp_path / "moved-venv" / "site-packages"
    broken = copy_with_recorded_python(outside_checkout["ParticleOnLine"], tmp_path / "fmu", path=str(gone))
    run = run_native(native_host, broken, "ParticleOnLine", loads=1, instances=1)
    assert run.returncode == 1, run.stderr
    assert "packages this FMU was built with are gone" in run.stderr and str(gone) in run.stderr


def test_missing_recorded_python_is_refused_with_its_file_named(native_host, outside_checkout, tmp_path):
    copy = Path(shutil.copytree(outside_checkout["ParticleOnLine"], tmp_path / "fmu"))
    (copy / build_fmu.PYTHON_CONFIG).unlink()
    run = run_native(native_host, copy, "ParticleOnLine", loads=1, instances=1)
    assert run.returncode == 1  # the host's own "fmi2Instantiate returned NULL", not a signal
    assert "stiffspring-python.cfg" in run.stderr and "fmi2Instantiate returned NULL" in run.stderr


def test_recorded_home_without_a_standard_library_is_refused_not_aborted(native_host, outside_checkout, tmp_path):
    """Py_Initialize aborts the process on a home with no standard library; the loader checks it first."""
    broken = copy_with_recorded_python(outside_checkout["ParticleOnLine"], tmp_path / "fmu", home="/nonexistent")
    run = run_native(native_host, broken, "ParticleOnLine", loads=1, instances=1)
    assert run.returncode == 1, run.stderr
    assert "no Python" in run.stderr and "/nonexistent" in run.stderr


def test_ctrl_c_stops_a_native_host_as_the_host_decides(native_host, outside_checkout):
    """The host's SIGINT disposition (here the default: end the process) survives Python's start in the FMU."""
    unzipdir = outside_checkout["MassSpring"]
    command = [str(native_host), *host_arguments(unzipdir, "MassSpring", 1, 1)]
    command[4] = "1e9"  # a run far longer than the test: only the interrupt can end it
    # the default action, whatever this test run inherited (a shell's background job ignores SIGINT)
    host = subprocess.Popen(command, env={}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        # Python is running and the slave imported once the host reports stepping
        assert host.stdout.readline() == "instance 0 stepping\n", host.stderr.read()
        host.send_signal(signal.SIGINT)
        host.wait(timeout=60)
    finally:
        host.kill()
    assert host.returncode == -signal.SIGINT, host.stderr.read()


def test_native_loader_compiles_without_warnings(compiler, tmp_path):
    command = [compiler, "-shared", "-fPIC", "-pthread", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{build_fmu.FMI2_HEADERS}"]
    command += [str(build_fmu.NATIVE_LOADER), "-o", str(tmp_path / "loader.so"), "-ldl"]
    subprocess.run(command, check=True)


def mapped_libpythons() -> set[str]:
    return {line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines() if "libpython" in line}


def test_python_host_reuses_its_interpreter(particle_unzipped):
    """In a Python process the loader loads no second libpython: the running interpreter serves the FMU."""
    before = mapped_libpythons()
    instantiated_in_python(particle_unzipped, "reuse").freeInstance()
    assert mapped_libpythons() == before

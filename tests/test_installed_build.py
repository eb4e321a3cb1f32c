"""`stiffspring build` from an installed package (not the checkout): the FMUs, the SSP, and a study's
built-in FMU names resolving to the folder it wrote."""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from stiffspring.build import c_compiler

ROOT = Path(__file__).resolve().parents[1]
#: The environment of the installed package's commands: without PYTHONPATH, which (set to run the tests
#: against a checkout) would put the checkout in front of the installed package.
INSTALLED_ENV = {name: value for name, value in os.environ.items() if name != "PYTHONPATH"}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A virtual environment with stiffspring installed from this checkout as a wheel would be (no
    editable link), by that environment's own pip (a pip run from this environment would uninstall
    this environment's stiffspring first); its dependencies are this environment's, through a .pth
    file written after the install."""
    venv = tmp_path_factory.mktemp("installed") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    # built from a copy, so that the build leaves nothing in the checkout
    source = tmp_path_factory.mktemp("source") / "stiffspring"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", ".venv", "dist", "out", "build", "*.egg-info",
                                                                "__pycache__", ".pytest_cache"))
    installed = subprocess.run([str(python), "-m", "pip", "install", "--no-deps", str(source)],
                               capture_output=True, text=True, env=INSTALLED_ENV)
    assert installed.returncode == 0, installed.stderr[-3000:]
    packages = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                                   check=True, capture_output=True, text=True).stdout.strip())
    (packages / "dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    return python


def run(python: Path, *args, cwd: Path, env=None):
    return subprocess.run([str(python), *args], cwd=cwd, capture_output=True, text=True, timeout=600,
                          env={**INSTALLED_ENV, **(env or {})})


def test_the_installed_package_is_not_the_checkout(installed, tmp_path):
    where = run(installed, "-c", "import stiffspring, fmu_src; print(stiffspring.__file__, fmu_src.__file__)",
                cwd=tmp_path)
    assert where.returncode == 0, where.stderr
    assert all(not Path(p).resolve().is_relative_to(ROOT) for p in where.stdout.split())


def test_stiffspring_build_from_the_installed_package_writes_fmus_that_run(installed, tmp_path):
    built = run(installed, "-m", "stiffspring.cli", "build", "--out", "fmus", cwd=tmp_path)
    assert built.returncode == 0, built.stderr
    assert {p.name for p in (tmp_path / "fmus").iterdir()} == {
        "ParticleOnLine.fmu", "DragController.fmu", "MassSpring.fmu", "DraggedParticle.ssp", "CraneTip.fmu",
        "Tether.fmu", "TetheredLoad.ssp", "CraneTip_OspModelDescription.xml", "Tether_OspModelDescription.xml"}
    if c_compiler() is not None:  # the native loader was compiled from the installed source
        names = zipfile.ZipFile(tmp_path / "fmus" / "ParticleOnLine.fmu").namelist()
        assert "binaries/linux64/ParticleOnLine-pythonfmu.so" in names and "resources/stiffspring-python.cfg" in names
    simulated = run(installed, "-c", "from fmpy import simulate_fmu\n"
                    "r = simulate_fmu('fmus/ParticleOnLine.fmu', stop_time=0.5, output_interval=0.01,\n"
                    "                 start_values={'k': 1e6, 'fy': 1e3})\n"
                    "print(r['constraint_error'].max())", cwd=tmp_path)
    assert simulated.returncode == 0, simulated.stderr
    assert float(simulated.stdout.split()[-1]) <= 1e-3 + 1e-12  # fy / k


def test_a_studys_built_in_fmu_name_resolves_to_the_folder_stiffspring_build_wrote(installed, tmp_path):
    assert run(installed, "-m", "stiffspring.cli", "build", "ParticleOnLine", cwd=tmp_path).returncode == 0
    where = run(installed, "-c", "from stiffspring.spec import resolve_fmu; from pathlib import Path\n"
                "print(resolve_fmu('ParticleOnLine', Path('.')))", cwd=tmp_path)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()) == tmp_path / "dist" / "ParticleOnLine.fmu"

"""Session fixtures: the FMUs are built once, from this checkout, into a temporary folder."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

import build_fmu


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory) -> Path:
    dest = tmp_path_factory.mktemp("dist")
    for name in build_fmu.FMUS:
        build_fmu.build(name, dest)
    for name in build_fmu.SSPS:
        build_fmu.build_ssp(name, dest)
    return dest


@pytest.fixture(scope="session")
def particle_fmu(fmu_dir) -> Path:
    return fmu_dir / "ParticleOnLine.fmu"


@pytest.fixture(scope="session")
def particle_unzipped(particle_fmu, tmp_path_factory) -> Path:
    from fmpy import extract

    target = tmp_path_factory.mktemp("ParticleOnLine")
    shutil.rmtree(target)
    return Path(extract(str(particle_fmu), unzipdir=str(target)))


@pytest.fixture(scope="session")
def drag_fmu(fmu_dir) -> Path:
    return fmu_dir / "DragController.fmu"


@pytest.fixture(scope="session")
def drag_unzipped(drag_fmu, tmp_path_factory) -> Path:
    from fmpy import extract

    target = tmp_path_factory.mktemp("DragController")
    shutil.rmtree(target)
    return Path(extract(str(drag_fmu), unzipdir=str(target)))


@pytest.fixture(scope="session")
def mass_spring_unzipped(fmu_dir, tmp_path_factory) -> Path:
    from fmpy import extract

    target = tmp_path_factory.mktemp("MassSpring")
    shutil.rmtree(target)
    return Path(extract(str(fmu_dir / "MassSpring.fmu"), unzipdir=str(target)))

"""Session fixtures: the FMUs are built once, from this checkout, into a temporary folder."""

from __future__ import annotations

from pathlib import Path

import pytest
from fmpy import extract

import build_fmu

PIPELINES = Path(__file__).resolve().parent.parent / "pipelines"
#: The scene file with ports the tests export as its own FMU (issue 23).
TETHER_SCENE = PIPELINES / "tether.json"


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory) -> Path:
    dest = tmp_path_factory.mktemp("dist")
    for name in build_fmu.FMUS:
        build_fmu.build(name, dest)
    for name, scene in build_fmu.SCENES.items():
        build_fmu.build_scene(PIPELINES / scene, name, dest)
    for name in build_fmu.SSPS:
        build_fmu.build_ssp(name, dest)
    return dest


def unzipped(fmu_dir: Path, name: str, tmp_path_factory) -> Path:
    """The FMU ``name`` extracted once per session, for FMU2Slave-driven tests."""
    return Path(extract(str(fmu_dir / f"{name}.fmu"), unzipdir=str(tmp_path_factory.mktemp(name) / "unzipped")))


@pytest.fixture(scope="session")
def particle_fmu(fmu_dir) -> Path:
    return fmu_dir / "ParticleOnLine.fmu"


@pytest.fixture(scope="session")
def drag_fmu(fmu_dir) -> Path:
    return fmu_dir / "DragController.fmu"


@pytest.fixture(scope="session")
def particle_unzipped(fmu_dir, tmp_path_factory) -> Path:
    return unzipped(fmu_dir, "ParticleOnLine", tmp_path_factory)


@pytest.fixture(scope="session")
def drag_unzipped(fmu_dir, tmp_path_factory) -> Path:
    return unzipped(fmu_dir, "DragController", tmp_path_factory)


@pytest.fixture(scope="session")
def mass_spring_unzipped(fmu_dir, tmp_path_factory) -> Path:
    return unzipped(fmu_dir, "MassSpring", tmp_path_factory)


@pytest.fixture(scope="session")
def tether_unzipped(fmu_dir, tmp_path_factory) -> Path:
    """``Tether.fmu``, exported from pipelines/tether.json by the build with the other FMUs."""
    return unzipped(fmu_dir, "Tether", tmp_path_factory)


@pytest.fixture(scope="session")
def crane_unzipped(fmu_dir, tmp_path_factory) -> Path:
    return unzipped(fmu_dir, "CraneTip", tmp_path_factory)

"""OMSimulator (issue 27): the shipped SSPs carry the annotation its importer needs and stay valid SSP 1.0;
where an OMSimulator binary is found (on PATH, or $OMSIMULATOR), it runs both to the documented values."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import xml.etree.ElementTree as ET

import pytest

from tests.conftest import PIPELINES

SSDS = ("DraggedParticle.ssd", "TetheredLoad.ssd")
OMS = "{https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd}"
SSD = "{http://ssp-standard.org/SSP1/SystemStructureDescription}"
SSC = "{http://ssp-standard.org/SSP1/SystemStructureCommon}"
BINARY = os.environ.get("OMSIMULATOR") or shutil.which("OMSimulator")


@pytest.mark.parametrize("name", SSDS)
def test_the_ssd_is_valid_ssp_1_0(name):
    from lxml import etree
    from fmpy.ssp.ssd import validate_tree

    validate_tree(etree.parse(str(PIPELINES / name)).getroot(), "SystemStructureDescription.xsd")  # (fmpy's SSP 1.0)


@pytest.mark.parametrize("name, step", [("DraggedParticle.ssd", "0.01"), ("TetheredLoad.ssd", "0.02")])
def test_the_ssd_names_its_fixed_step_master_for_omsimulator(name, step):
    root = ET.parse(PIPELINES / name).getroot()
    master = root.find(f"{SSD}System/{SSD}Annotations/{SSC}Annotation[@type='org.openmodelica']/{OMS}Annotations/"
                       f"{OMS}SimulationInformation/{OMS}FixedStepMaster")
    assert master is not None and master.get("description") == "oms-ma" and master.get("stepSize") == step
    experiment = root.find(f"{SSD}DefaultExperiment/{SSD}Annotations/{SSC}Annotation/{OMS}Annotations")
    assert experiment is not None  # (without it OMSimulator warns "Wrong/deprecated content detected")


def omsimulator(ssp, stop, tmp_path):
    run = subprocess.run([BINARY, f"--stopTime={stop}", "--resultFile=result.csv", "--emitEvents=false", str(ssp)],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "warning" not in run.stdout.lower() + run.stderr.lower(), run.stdout[-2000:]
    with open(tmp_path / "result.csv") as file:
        rows = list(csv.reader(file))
    header = [name.strip().strip('"') for name in rows[0]]
    return run.stdout, {name: float(value) for name, value in zip(header, rows[-1])}


@pytest.mark.skipif(BINARY is None, reason="no OMSimulator binary (set $OMSIMULATOR or put it on PATH)")
def test_omsimulator_runs_the_dragged_particle_to_its_equilibrium(fmu_dir, tmp_path):
    _, last = omsimulator(fmu_dir / "DraggedParticle.ssp", 5, tmp_path)
    prefix = "DraggedParticle.DraggedParticle.particle"
    assert last[f"{prefix}.x"] == pytest.approx(1.0, abs=1e-9) and last[f"{prefix}.y"] == pytest.approx(0.1, abs=1e-9)


@pytest.mark.skipif(BINARY is None, reason="no OMSimulator binary (set $OMSIMULATOR or put it on PATH)")
def test_omsimulator_runs_the_tethered_load_as_libcosim(fmu_dir, tmp_path):
    stdout, last = omsimulator(fmu_dir / "TetheredLoad.ssp", 2, tmp_path)
    prefix = "TetheredLoad.TetheredLoad.tether"
    assert "Alg. loop" not in stdout
    # (libcosim's values at 2 s, docs/ports.md)
    assert last[f"{prefix}.load.y"] == pytest.approx(0.792185, abs=1e-6)
    assert last[f"{prefix}.top.fz"] == pytest.approx(-570.173427, abs=1e-5)

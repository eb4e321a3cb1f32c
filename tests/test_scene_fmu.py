"""One FMU per scene (issue 23): `stiffspring build --scene` exports a scene with ports, its variables named
per port, its scene in its resources, its OSP-IS description beside it; MassSpring.fmu keeps its own."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu

import build_fmu
from fmu_src.mass_spring import MassSpring
from fmu_src.osp import osp_model_description
from fmu_src.scene_fmu import scene_slave
from tests.conftest import TETHER_SCENE
from tests.fmu_driver import Driven
from tests.helpers import initialized

#: The tether's weight below its top: 19 particles of 0.5 kg and the 50 kg load.
TETHER_WEIGHT = (19 * 0.5 + 50.0) * 9.81


@pytest.fixture(scope="module")
def tether_class():
    return scene_slave("Tether", TETHER_SCENE)


def test_an_exported_scene_names_its_variables_per_port(tether_class):
    names = [variable.name for variable in tether_class.declared()]
    assert "scene" not in names and "fx" not in names and "x" not in names
    ports = [name for name in names if "." in name]
    assert ports == [f"top.{q}" for q in ("x", "y", "z", "vx", "vy", "vz", "fx", "fy", "fz", "fx_end", "fy_end",
                                          "fz_end")] + [f"load.{q}" for q in ("x", "y", "z", "vx", "vy", "vz")]


def test_a_motion_ports_inputs_start_at_its_particle(tether_class):
    by_name = {variable.name: variable for variable in tether_class.declared()}
    assert [by_name[f"top.{axis}"].default for axis in ("x", "y", "z", "vx", "vy", "vz")] == [0.0] * 6
    assert by_name["top.x"].causality.name == "input" and by_name["top.fx"].causality.name == "output"


def test_the_tether_at_rest_pulls_its_driver_with_its_weight(tether_class):
    slave = initialized(tether_class)
    assert slave.__dict__["top.fz"] == pytest.approx(-TETHER_WEIGHT, rel=1e-9)
    assert slave.__dict__["top.fz_end"] == pytest.approx(-TETHER_WEIGHT, rel=1e-9)


def test_the_tether_follows_its_driver(tether_class):
    slave = initialized(tether_class, h=1e-3)
    t = 0.0
    for _ in range(20):
        slave.__dict__["top.vx"], slave.__dict__["top.x"] = 1.0, t
        assert slave.do_step(t, 0.05), slave._refusal
        t += 0.05
    assert slave.__dict__["load.x"] > 0.05  # (the load swings after the top, behind it)
    assert slave.__dict__["top.fx"] < 0  # (and pulls the driver back)


def test_a_non_finite_motion_input_is_refused_naming_it(tether_class, caplog):
    slave = initialized(tether_class)
    slave.__dict__["top.vy"] = float("nan")
    assert not slave.do_step(0.0, 0.05)
    assert "`top.vy` must be finite, got nan (velocity of port top's driver" in caplog.text


def test_mass_spring_drags_a_ported_scenes_first_force_port(tmp_path):
    scene = tmp_path / "pair.json"
    scene.write_text('{"particles": {"position": [[0,0,0],[1,0,0]], "mass": 1},'
                     ' "ports": [{"name": "a", "particle": 1, "drive": "force"}]}')
    slave = initialized(MassSpring, scene=str(scene), fx=2.0, method="rosenbrock")  # (exact on x = a t^2 / 2)
    assert slave.do_step(0.0, 0.5)
    assert slave.x == pytest.approx(1.0 + 0.5 * 2.0 * 0.25, rel=1e-12)


def test_mass_spring_refuses_a_scene_it_cannot_drag(tmp_path):
    scene = tmp_path / "driven.json"
    scene.write_text('{"particles": {"position": [[0,0,0],[1,0,0]], "mass": 1},'
                     ' "springs": {"pairs": [[0, 1]], "stiffness": 1, "rest_length": null},'
                     ' "ports": [{"name": "a", "particle": 0, "drive": "motion"}]}')
    slave = MassSpring(instance_name="test")
    slave.scene = str(scene)
    slave.setup_experiment(0.0, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert "has no handle or force port for fx, fy, fz" in slave._refusal


# -- the exported FMU --------------------------------------------------------------

def test_the_exported_fmu_validates(fmu_dir):
    from fmpy.validation import validate_fmu
    assert validate_fmu(str(fmu_dir / "Tether.fmu")) == []


def test_the_exported_fmu_holds_its_scene_and_description(fmu_dir):
    with zipfile.ZipFile(fmu_dir / "Tether.fmu") as archive:
        assert archive.read("resources/Tether_scene.json") == TETHER_SCENE.read_bytes()
        assert archive.read("resources/Tether_OspModelDescription.xml") == (
            fmu_dir / "Tether_OspModelDescription.xml").read_bytes()


def test_the_exported_fmu_uses_structured_names(fmu_dir):
    description = read_model_description(str(fmu_dir / "Tether.fmu"))
    assert description.variableNamingConvention == "structured"
    units = {v.name: v.unit for v in description.modelVariables}
    assert units["top.fx"] == "N" and units["top.vx"] == "m/s" and units["load.z"] == "m"


def test_the_osp_description_pairs_force_and_velocity_of_each_port(fmu_dir):
    description = read_model_description(str(fmu_dir / "Tether.fmu"))
    causality = {v.name: v.causality for v in description.modelVariables}
    root = ET.parse(fmu_dir / "Tether_OspModelDescription.xml").getroot()
    ns = {"osp": root.tag[1:].split("}")[0]}
    port = root.find("osp:VariableGroups/osp:LinearMechanicalPort[@name='top']", ns)
    force = [v.get("ref") for v in port.find("osp:Force", ns)]
    velocity = [v.get("ref") for v in port.find("osp:LinearVelocity", ns)]
    assert force == ["top.fx", "top.fy", "top.fz"] and velocity == ["top.vx", "top.vy", "top.vz"]
    assert {causality[name] for name in force} == {"output"} and {causality[name] for name in velocity} == {"input"}


def test_every_variable_the_osp_description_names_exists(fmu_dir, tether_class):
    names = {v.name for v in read_model_description(str(fmu_dir / "Tether.fmu")).modelVariables}
    refs = {element.get("ref") for element in ET.fromstring(osp_model_description(tether_class)).iter()
            if element.get("ref")}
    assert refs and refs <= names


def test_the_exported_fmu_runs_in_fmpy_as_in_process(fmu_dir, tether_class):
    inputs = np.array([(0.0, 1.0, 0.0), (1.0, 1.0, 1.0)], dtype=[("time", float), ("top.vx", float), ("top.x", float)])
    result = simulate_fmu(str(fmu_dir / "Tether.fmu"), stop_time=0.5, output_interval=0.05, input=inputs,
                          start_values={"h": 1e-3}, output=["top.fx", "load.x"])
    slave = initialized(tether_class, h=1e-3)
    t = 0.0
    for _ in range(10):
        slave.__dict__["top.vx"], slave.__dict__["top.x"] = 1.0, t
        assert slave.do_step(t, 0.05)
        t += 0.05
    assert result["top.fx"][-1] == pytest.approx(slave.__dict__["top.fx"], rel=1e-9)
    assert result["load.x"][-1] == pytest.approx(slave.__dict__["load.x"], rel=1e-9)


def test_the_exported_fmus_state_continues_bit_for_bit(tether_unzipped):
    driven = Driven(tether_unzipped, start_values={"h": 1e-3})
    driven.set("top.vx", 0.7)
    driven.run([0.05] * 3)
    blob = driven.serialized_state()
    time = driven.time
    reference = driven.run([0.05] * 3)
    fresh = Driven(tether_unzipped, instance_name="fresh", start_values={"h": 1e-3})
    fresh.restore_serialized(blob, time)
    assert fresh.get("top.vx") == 0.7  # (the inputs are in the state)
    assert fresh.run([0.05] * 3) == reference
    driven.close()
    fresh.close()


# -- the command ---------------------------------------------------------------

def build_command(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "stiffspring.cli", "build", *args], capture_output=True, text=True,
                          cwd=cwd)


@pytest.mark.parametrize("name, said", [("9Lives", "--name '9Lives' must be a name"),
                                        ("MassSpring", "--name 'MassSpring' must be a name"),
                                        ("class", "--name 'class' must be a name")])
def test_a_bad_fmu_name_is_refused(tmp_path, name, said):
    with pytest.raises(SystemExit, match=said):
        build_fmu.build_scene(TETHER_SCENE, name, tmp_path)


def test_a_scene_without_ports_is_sent_to_mass_spring(tmp_path):
    scene = tmp_path / "plain.json"
    scene.write_text('{"particles": {"position": [[0,0,0]], "mass": 1}, "handle": 0}')
    with pytest.raises(SystemExit, match="declares no `ports` or `probes`; a scene dragged at its handle runs in "
                                         "MassSpring.fmu"):
        build_fmu.build_scene(scene, "Plain", tmp_path)


def test_a_bad_scene_is_refused_naming_the_field(tmp_path):
    scene = tmp_path / "bad.json"
    scene.write_text('{"particles": {"position": [[0,0,0]], "mass": 1}, "ports": [{"name": "a", "particle": 3, '
                     '"drive": "force"}]}')
    with pytest.raises(SystemExit, match="`ports.particle` of port `a` must be a particle index 0..0"):
        build_fmu.build_scene(scene, "Bad", tmp_path)


def test_the_command_needs_a_name_with_its_scene(tmp_path):
    result = build_command("--scene", str(TETHER_SCENE), "--out", str(tmp_path))
    assert result.returncode == 2 and "--scene FILE and --name NAME go together" in result.stderr

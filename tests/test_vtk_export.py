"""`stiffspring export-vtk`: a run recorded through the MassSpring FMU (driven by fmpy), written as a VTK
time series and read back with xml.etree: the points are the recorded positions exactly, the lines the
scene's springs, the strains (l - L) / L, the .pvd every frame exported with its time, in order; an
input that is not a recording or a folder that cannot be written is refused naming it."""

from __future__ import annotations

import base64
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from integrator.model.builders import load_scene
from stiffspring import vtk_export
from stiffspring.recording import load
from tests.fmu_driver import Driven

ROOT = Path(__file__).resolve().parents[1]
#: The runs recorded: a chain dragged sideways and down (it swings in x-z), and a small cloth falling.
SCENES = {"chain": dict(scene="chain:8", h=0.005, fx=2.0, fz=-1.0), "cloth": dict(scene="cloth:4", h=0.005)}
STEPS, STEP = 7, 0.01
#: numpy's type of each VTK type the export writes.
NUMPY_TYPES = {"Float64": "<f8", "Int32": "<i4", "Int64": "<i8", "UInt8": "u1"}


@pytest.fixture(scope="module", params=list(SCENES))
def recorded(request, mass_spring_unzipped, tmp_path_factory) -> Path:
    """The run of one of SCENES through the FMU: its initial state and STEPS steps of STEP."""
    path = tmp_path_factory.mktemp(request.param) / f"{request.param}.npys"
    fmu = Driven(mass_spring_unzipped, start_values={**SCENES[request.param], "record": str(path)})
    try:
        assert all(fmu.step(STEP) for _ in range(STEPS)), fmu.refusals
    finally:
        fmu.close()
    return path


@pytest.fixture(scope="module", params=vtk_export.ENCODINGS)
def exported(request, recorded, tmp_path_factory) -> vtk_export.VtkSeries:
    out = tmp_path_factory.mktemp(f"vtk_{request.param}")
    return vtk_export.export_vtk(load(recorded), out, stem=recorded.stem, encoding=request.param)


def read_array(element: ET.Element) -> np.ndarray:
    """A DataArray's values, shape (tuples,) or (tuples, components), as the VTK XML format defines them."""
    dtype = np.dtype(NUMPY_TYPES[element.get("type")])
    text = element.text or ""
    if element.get("format") == "ascii":
        values = np.array(text.split(), dtype=float if dtype.kind == "f" else int).astype(dtype)
    else:
        assert element.get("format") == "binary"
        raw = base64.b64decode(text)
        count = int(np.frombuffer(raw[:8], "<u8")[0])  # header_type UInt64: the byte count first
        assert count == len(raw) - 8
        values = np.frombuffer(raw[8:], dtype)
    components = int(element.get("NumberOfComponents", "1"))
    return values.reshape(-1, components) if components > 1 else values


def read_frame(path: Path) -> dict:
    """The arrays of one exported .vtp, by name (``points``, ``connectivity``, ``velocity``, ...), and its counts."""
    root = ET.parse(path).getroot()
    assert (root.get("type"), root.get("byte_order"), root.get("header_type")) == ("PolyData", "LittleEndian",
                                                                                     "UInt64")
    piece = root.find("PolyData/Piece")
    frame = {"points": read_array(piece.find("Points/DataArray")),
             "time": read_array(root.find("PolyData/FieldData/DataArray[@Name='TimeValue']")),
             "counts": {name: int(piece.get(name)) for name in ("NumberOfPoints", "NumberOfLines", "NumberOfVerts",
                                                                "NumberOfPolys", "NumberOfStrips")}}
    for section in ("PointData", "CellData", "Lines"):
        for element in piece.findall(f"{section}/DataArray"):
            frame[element.get("Name")] = read_array(element)
    return frame


def read_frames(series: vtk_export.VtkSeries) -> list[dict]:
    return [read_frame(path) for path in series.frames]


def stacked(series, name) -> np.ndarray:
    return np.stack([frame[name] for frame in read_frames(series)])


@pytest.fixture(scope="module")
def run(recorded):
    return load(recorded)


def test_the_points_are_the_recorded_positions(exported, run):
    np.testing.assert_array_equal(stacked(exported, "points"), run.positions)


def test_the_velocities_are_the_recorded_velocities(exported, run):
    np.testing.assert_array_equal(stacked(exported, "velocity"), run.velocities)


def test_the_pinned_flags_are_the_scenes(exported, run, recorded):
    pinned = load_scene(SCENES[recorded.stem]["scene"]).scene.pinned
    np.testing.assert_array_equal(stacked(exported, "pinned"), np.broadcast_to(pinned, run.positions.shape[:2]))


def test_the_lines_join_the_scenes_springs(exported, run, recorded):
    pairs = load_scene(SCENES[recorded.stem]["scene"]).scene.springs.pairs
    np.testing.assert_array_equal(stacked(exported, "connectivity"),
                                  np.broadcast_to(pairs.ravel(), (len(run.times), pairs.size)))


def test_the_lines_arrays_have_one_component(exported):
    """(VTK's reader refuses a connectivity of pairs: each cell's points one after the other)"""
    lines = ET.parse(exported.frames[0]).getroot().findall("PolyData/Piece/Lines/DataArray")
    assert [element.get("NumberOfComponents", "1") for element in lines] == ["1", "1"]


def test_each_line_ends_where_the_next_begins(exported, run):
    """VTK XML 1.0's offsets: where each cell's points end in the connectivity (2, 4, 6, ...)."""
    offsets = 2 * np.arange(1, len(run.pairs) + 1)
    np.testing.assert_array_equal(stacked(exported, "offsets"),
                                  np.broadcast_to(offsets, (len(run.times), len(offsets))))


def test_the_strain_is_the_length_over_the_rest_length_minus_one(exported, run):
    ends = run.positions[:, run.pairs[:, 0]] - run.positions[:, run.pairs[:, 1]]
    expected = np.linalg.norm(ends, axis=-1) / run.rest_length - 1
    assert np.ptp(expected) > 1e-4  # (the springs stretch and differ: a strain field worth comparing)
    np.testing.assert_allclose(stacked(exported, "strain"), expected, rtol=0, atol=1e-15)


def test_the_counts_declared_are_the_particles_and_the_springs(exported, run):
    expected = {"NumberOfPoints": run.positions.shape[1], "NumberOfLines": len(run.pairs), "NumberOfVerts": 0,
                "NumberOfPolys": 0, "NumberOfStrips": 0}
    assert [frame["counts"] for frame in read_frames(exported)] == [expected] * len(run.times)


def test_each_frame_holds_its_time(exported, run):
    np.testing.assert_array_equal(stacked(exported, "time")[:, 0], run.times)


def collection_entries(pvd: Path) -> list[tuple[float, str]]:
    root = ET.parse(pvd).getroot()
    assert root.get("type") == "Collection"
    return [(float(entry.get("timestep")), entry.get("file")) for entry in root.findall("Collection/DataSet")]


@pytest.mark.parametrize("every", [1, 3])
def test_the_collection_lists_every_frame_exported_with_its_time_in_order(run, tmp_path, every):
    series = vtk_export.export_vtk(run, tmp_path, stem="run", every=every)
    frames = range(0, STEPS + 1, every)
    assert collection_entries(series.collection) == [(run.times[i], f"run_{i:06d}.vtp") for i in frames]


def test_the_files_the_collection_lists_are_beside_it(exported):
    assert [exported.collection.parent / name for _, name in collection_entries(exported.collection)] == \
        exported.frames


def test_ascii_writes_every_number_as_text(recorded, tmp_path):
    series = vtk_export.export_vtk(load(recorded), tmp_path, stem="run", encoding="ascii")
    formats = {element.get("format") for element in ET.parse(series.frames[-1]).getroot().iter("DataArray")}
    assert formats == {"ascii"}


def test_vtks_own_reader_reads_the_points_and_the_strain(exported, run):
    """(vtk is in the test extra only: the export itself needs none)"""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(exported.frames[-1]))
    reader.Update()
    polydata = reader.GetOutput()
    np.testing.assert_array_equal(vtk_to_numpy(polydata.GetPoints().GetData()), run.positions[-1])
    np.testing.assert_array_equal(vtk_to_numpy(polydata.GetCellData().GetArray("strain")),
                                  read_frame(exported.frames[-1])["strain"])


# -- the command ---------------------------------------------------------------------------------
def test_the_stiffspring_command_exports_every_kth_frame(recorded, tmp_path, capsys):
    from stiffspring.cli import main

    assert main(["export-vtk", str(recorded), "--out", str(tmp_path / "vtk"), "--every", "4"]) == 0
    assert [name for _, name in collection_entries(tmp_path / "vtk" / f"{recorded.stem}.pvd")] == \
        [f"{recorded.stem}_000000.vtp", f"{recorded.stem}_000004.vtp"]
    assert "2 frames of 8 recorded" in capsys.readouterr().out


def test_the_module_runs_as_a_program(recorded, tmp_path):
    done = subprocess.run([sys.executable, "-m", "stiffspring.vtk_export", str(recorded), "--out", str(tmp_path),
                           "--ascii"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / f"{recorded.stem}.pvd").exists() and "8 frames of 8 recorded" in done.stdout


def test_a_file_that_is_not_a_recording_is_refused_naming_it(tmp_path, capsys):
    path = tmp_path / "other.npy"
    np.save(path, np.arange(3))
    assert vtk_export.main([str(path), "--out", str(tmp_path / "vtk")]) == 1
    assert "other.npy" in capsys.readouterr().err
    assert not (tmp_path / "vtk").exists()


def test_a_missing_recording_is_refused_naming_it(tmp_path, capsys):
    assert vtk_export.main([str(tmp_path / "no_such_run.npys"), "--out", str(tmp_path / "vtk")]) == 1
    assert "no_such_run.npys" in capsys.readouterr().err


@pytest.mark.parametrize("case", ["a file", "below a file"])
def test_an_output_folder_that_cannot_be_made_is_refused_naming_it(recorded, tmp_path, capsys, case):
    (tmp_path / "a_file").write_text("")
    out = {"a file": tmp_path / "a_file", "below a file": tmp_path / "a_file" / "vtk"}[case]
    assert vtk_export.main([str(recorded), "--out", str(out)]) == 1
    assert f"the output folder {str(out)!r} cannot be made" in capsys.readouterr().err

"""A recorded MassSpring run as a VTK time series for ParaView: ``export-vtk FILE --out DIR [--every K]``.

FILE is what the FMU's ``record`` parameter wrote (:mod:`stiffspring.recording`). DIR (made if
missing) receives one PolyData file per frame exported, ``<stem>_<frame>.vtp`` (``<stem>``: FILE's
name without its suffix; ``<frame>``: the frame's index in the recording, at least six digits, so
``--every 10`` writes ``run_000000.vtp``, ``run_000010.vtp``, ...), and last the collection
``<stem>.pvd`` that lists them with their times, which ParaView opens as one dataset with a time axis.

Each ``.vtp`` holds

- points: the particles' positions, m;
- lines: one per spring, the two particles it joins, in the recording's order of springs;
- point data ``velocity`` (m/s, 3 components) and ``pinned`` (UInt8: 1 pinned, 0 free);
- cell data ``strain``: each spring's ``(l - L) / L`` (L: its rest length), negative where it is
  compressed (the animation colours ``|l - L| / L``; a spring of rest length 0 has its length, m);
- field data ``TimeValue``: the frame's time, s (what ParaView shows when one ``.vtp`` is opened alone).

The files are VTK's XML formats (PolyData version 1.0: cell offsets are the end of each cell,
``header_type`` UInt64; the Collection version 0.1, as ParaView writes it), written here with numpy
and ElementTree: exporting needs neither vtk nor meshio. Numbers are written exactly either way:
by default as binary, base64 inline (the float64 bytes after the UInt64 count of bytes the format
puts first); with ``--ascii`` as text, each number the shortest decimal that reads back as the same
float (Python's ``repr``), to read by eye, at 1.6 times the size and 20 times the time (``cloth:100``,
this machine: 2.2 MB and 17 ms a frame in binary, 3.5 MB and 0.4 s as text). Why inline base64 and
not VTK's "appended raw" data, 3/4 of its size: raw bytes after the XML leave a file that is not
XML, which ParaView reads but an XML parser does not; inline, each file stays a document any XML
tool (and the tests) can read.

Run as ``python -m stiffspring.vtk_export FILE --out DIR``.
"""

from __future__ import annotations

import argparse
import base64
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import numpy as np

from stiffspring.animate import frames_to_draw, positive_int
from stiffspring.recording import Recording, RecordingError, load, spring_strain

#: How the numbers of a DataArray are written: VTK's ``format`` attribute.
ENCODINGS = ("binary", "ascii")
#: The frame index in a ``.vtp`` name has at least this many digits (more in a longer run): the names sort as
#: the numbers do.
FRAME_DIGITS = 6
#: The VTK type name of each numpy type written (little-endian: the files say byte_order="LittleEndian").
VTK_TYPES = {np.dtype("<f8"): "Float64", np.dtype("<i4"): "Int32", np.dtype("<i8"): "Int64", np.dtype("u1"): "UInt8"}
#: The lines' indices are Int32 while they fit, Int64 above: a cloth has about 6 springs a particle, and in
#: Int64 their connectivity and offsets would be most of a binary file.
INT32_LIMIT = 2**31 - 1
#: The byte count before each binary DataArray's bytes (the files' ``header_type``).
HEADER_TYPE, HEADER_DTYPE = "UInt64", np.dtype("<u8")


class VtkSeries(NamedTuple):
    """What :func:`export_vtk` wrote.

    Attributes
    ----------
    collection : Path
        The ``.pvd`` file, to open in ParaView.
    frames : list of Path
        The ``.vtp`` files it lists, in time order.
    times : ndarray, shape (len(frames),)
        Each one's time, s.
    """

    collection: Path
    frames: list[Path]
    times: np.ndarray


def data_array(values: np.ndarray, *, encoding: str, name: str | None = None) -> ET.Element:
    """One VTK ``DataArray`` holding ``values``: shape (tuples,) or (tuples, components), one of VTK_TYPES."""
    values = np.asarray(values)
    vtk_type = VTK_TYPES[values.dtype]
    element = ET.Element("DataArray", type=vtk_type, format=encoding)
    if name is not None:
        element.set("Name", name)
    if values.ndim == 2:
        element.set("NumberOfComponents", str(values.shape[1]))
    if encoding == "ascii":
        # one tuple a line; repr of a Python float is the shortest text that reads back as the same float
        rows = values.reshape(len(values), -1).tolist()
        element.text = "\n" + "".join(" ".join(map(repr, row)) + "\n" for row in rows)
    else:
        raw = np.ascontiguousarray(values).tobytes()
        element.text = base64.b64encode(np.array(len(raw), HEADER_DTYPE).tobytes() + raw).decode("ascii")
    return element


def _vtk_file(kind: str) -> ET.Element:
    if kind == "Collection":  # (as ParaView writes a .pvd: it holds no data, so no header_type)
        return ET.Element("VTKFile", type=kind, version="0.1", byte_order="LittleEndian")
    return ET.Element("VTKFile", type=kind, version="1.0", byte_order="LittleEndian", header_type=HEADER_TYPE)


def polydata(positions: np.ndarray, velocities: np.ndarray, pairs: np.ndarray, pinned: np.ndarray,
             strain: np.ndarray, time: float, *, encoding: str = "binary") -> ET.ElementTree:
    """One frame as a VTK XML PolyData document: particles as points, springs as lines.

    Parameters
    ----------
    positions, velocities : ndarray, shape (particles, 3)
        m, m/s.
    pairs : ndarray of int, shape (springs, 2)
        The particles each spring joins.
    pinned : ndarray of bool, shape (particles,)
    strain : ndarray, shape (springs,)
        Each spring's, written as cell data.
    time : float
        s, written as the field ``TimeValue``.
    encoding : {"binary", "ascii"}
    """
    root = _vtk_file("PolyData")
    dataset = ET.SubElement(root, "PolyData")
    field = ET.SubElement(dataset, "FieldData")
    field.append(data_array(np.array([time], "<f8"), encoding=encoding, name="TimeValue"))
    field[0].set("NumberOfTuples", "1")  # (VTK's reader reads a field array's length here: no points to count)
    piece = ET.SubElement(dataset, "Piece", NumberOfPoints=str(len(positions)), NumberOfVerts="0",
                          NumberOfLines=str(len(pairs)), NumberOfStrips="0", NumberOfPolys="0")
    point_data = ET.SubElement(piece, "PointData", Vectors="velocity")
    point_data.append(data_array(np.asarray(velocities, "<f8"), encoding=encoding, name="velocity"))
    point_data.append(data_array(np.asarray(pinned, "u1"), encoding=encoding, name="pinned"))
    cell_data = ET.SubElement(piece, "CellData", Scalars="strain")
    cell_data.append(data_array(np.asarray(strain, "<f8"), encoding=encoding, name="strain"))
    ET.SubElement(piece, "Points").append(data_array(np.asarray(positions, "<f8"), encoding=encoding))
    lines = ET.SubElement(piece, "Lines")
    index = "<i4" if max(2 * len(pairs), len(positions)) <= INT32_LIMIT else "<i8"
    # (one component, as VTK's reader requires of cell arrays: a spring's two ends one after the other)
    lines.append(data_array(np.asarray(pairs, index).ravel(), encoding=encoding, name="connectivity"))
    lines.append(data_array(np.arange(2, 2 * len(pairs) + 1, 2, dtype=index), encoding=encoding, name="offsets"))
    return ET.ElementTree(root)


def collection(entries) -> ET.ElementTree:
    """The ``.pvd`` document listing ``entries``, pairs (time, file name relative to the ``.pvd``), in order."""
    root = _vtk_file("Collection")
    listed = ET.SubElement(root, "Collection")
    for time, name in entries:
        ET.SubElement(listed, "DataSet", timestep=repr(float(time)), group="", part="0", file=name)
    return ET.ElementTree(root)


def _write(document: ET.ElementTree, path: Path) -> None:
    ET.indent(document)
    try:
        document.write(path, encoding="utf-8", xml_declaration=True)
    except OSError as error:
        raise RecordingError(f"{str(path)!r} cannot be written: {error.strerror or error}") from None


def export_vtk(recording: Recording, out: Path, *, stem: str, every: int = 1,
               encoding: str = "binary") -> VtkSeries:
    """Write every ``every``-th frame of ``recording`` into the folder ``out``, then the ``.pvd`` that lists them.

    The frames are ``<stem>_<frame>.vtp``, the collection ``<stem>.pvd`` (see the module's docstring).

    The ``.pvd`` is written last: one on disk lists frames that were all written completely. Files of
    the same names are replaced; other files in ``out`` are left alone.

    Raises
    ------
    RecordingError
        The recording holds no frame, or ``out`` (or a file in it) cannot be written; the message names it.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"`encoding` must be one of {ENCODINGS}, got {encoding!r}")
    if not (isinstance(every, int) and every >= 1):
        raise ValueError(f"`every` must be an integer of at least 1, got {every!r}")
    count = len(recording.times)
    if count == 0:
        raise RecordingError("the recording holds no frame")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise RecordingError(f"the output folder {str(out)!r} cannot be made: {error.strerror or error}; name a "
                             "folder you may write to (it is made if missing)") from None
    digits = max(FRAME_DIGITS, len(str(count - 1)))
    exported = frames_to_draw(count, every)
    paths = []
    for frame in exported:
        positions = recording.positions[frame]
        strain = spring_strain(positions, recording.pairs, recording.rest_length, signed=True)
        path = out / f"{stem}_{frame:0{digits}d}.vtp"
        _write(polydata(positions, recording.velocities[frame], recording.pairs, recording.pinned, strain,
                        float(recording.times[frame]), encoding=encoding), path)
        paths.append(path)
    times = recording.times[list(exported)]
    pvd = out / f"{stem}.pvd"
    _write(collection(zip(times, (path.name for path in paths))), pvd)
    return VtkSeries(pvd, paths, times)


def parser() -> argparse.ArgumentParser:
    commands = argparse.ArgumentParser(
        prog="stiffspring export-vtk",
        description="Write a run the MassSpring FMU recorded (its `record` parameter) as a VTK time series that "
                    "ParaView opens: a .vtp file per frame (particles as points with their velocity and a pinned "
                    "flag, springs as lines with their strain) and a .pvd file listing them with their times.")
    commands.add_argument("file", type=Path, help="the recording the FMU wrote")
    commands.add_argument("--out", type=Path, required=True,
                          help="the folder to write into (made if missing): FILE's name.pvd and one .vtp per frame")
    commands.add_argument("--every", type=positive_int, default=1,
                          help="export every K-th recorded frame, from the first (default 1: all)")
    commands.add_argument("--ascii", action="store_true",
                          help="numbers as text, to read by eye (default: base64 binary, a third of the size); "
                               "exact either way")
    return commands


def main(argv: list[str] | None = None) -> int:
    """``stiffspring export-vtk``: 0 when the series was written, 1 with a message on stderr when not."""
    arguments = parser().parse_args(argv)
    try:
        # (memory-mapped: a frame at a time is read, so a long run of a large cloth need not fit in memory)
        recording = load(arguments.file, mmap=True)
        series = export_vtk(recording, arguments.out, stem=arguments.file.stem, every=arguments.every,
                            encoding="ascii" if arguments.ascii else "binary")
    except RecordingError as error:
        print(f"stiffspring export-vtk: {error}", file=sys.stderr)
        return 1
    print(f"{series.collection}: {len(series.frames)} frames of {len(recording.times)} recorded, "
          f"t = {series.times[0]:g} to {series.times[-1]:g} s (open it in ParaView)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

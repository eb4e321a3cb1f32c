"""A MassSpring run's recording: the scene once, then every particle's position and velocity per frame.

The file is a stream of NPY arrays (NumPy's own ``.npy`` format, one after another, as successive
``np.save`` calls to one open file write them; NumPy's ``np.save`` documents reading them back with
successive ``np.load`` calls)::

    meta         0-d unicode array: JSON {"format": "stiffspring-recording", "version": 1, "model",
                 "scene", "particles": n, "springs": s, "handle", "start_time"}
    pairs        int64, shape (s, 2): the particles each spring joins
    rest_length  float64, shape (s,): each spring's rest length, m
    pinned       bool, shape (n,)
    mass         float64, shape (n,), kg
    frame ...    0-d structured array (time f8, x f8 (n, 3), v f8 (n, 3)), every frame
                 with the same NPY header: the initial state, then one per communication step

Why this layout: it is append-only (a frame is written, flushed to the operating system, and
nothing written before it is touched again, so a host that terminates, resets, frees the instance
or dies leaves every frame before), it is fixed-size per frame (a frame's offset is its index
times the frame size: a restored state truncates the file at a computed offset, and a reader can
memory-map the frames), and it needs nothing but numpy, which the FMU already runs on in the
host's Python. The alternatives: ``.npz`` is a zip archive, not appendable (its directory sits at
the end); HDF5 needs h5py in the host's Python, and a process killed with the file open can leave
the whole file unreadable (unless SWMR mode); a VTK time series (``.vtp`` per step and a ``.pvd``
index) opens in ParaView, but is a folder of files per run and an index rewritten at every step
(``stiffspring export-vtk`` makes one from a recording, after the run).

A frame replaces every frame at or after its time (see :meth:`Recorder.write`): after an FMU
state is restored, the recording is the history that led to the restored state and onward, its
times strictly increasing.
"""

from __future__ import annotations

import io
import json
import os
from array import array
from bisect import bisect_left
from typing import NamedTuple

import numpy as np

RECORDING_FORMAT = "stiffspring-recording"
RECORDING_VERSION = 1
#: The arrays before the first frame, in order, each with its dtype.
SCENE_ARRAYS = (("pairs", np.int64), ("rest_length", np.float64), ("pinned", np.bool_), ("mass", np.float64))
#: Frames this close (relative to the time) to a new frame's time are replaced by it: the same
#: communication point reached by other round-off (the hosts' time arithmetic, see slave_support).
SAME_TIME = 1e-9


class RecordingError(ValueError):
    """A recording that cannot be written or read; the message names the file."""


def frame_dtype(particles: int) -> np.dtype:
    """One frame: the time, s, and every particle's position, m, and velocity, m/s."""
    return np.dtype([("time", "<f8"), ("x", "<f8", (particles, 3)), ("v", "<f8", (particles, 3))])


def _npy_header(value: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, value, allow_pickle=False)
    return buffer.getvalue()[:len(buffer.getvalue()) - value.nbytes]


class Recorder:
    """Writes one run's recording to ``path``: :meth:`open` writes the scene, :meth:`write` each frame.

    Parameters
    ----------
    path : str
        The file (created or replaced; relative to the working directory).
    scene : integrator.Scene
        Its springs, pinned particles, masses and handle are written once.
    meta : dict
        JSON-able fields added to the ``meta`` array (the scene's name, the model).
    """

    def __init__(self, path: str, scene, *, start_time: float, meta: dict):
        self.path = path
        self._particles = scene.n_particles
        springs = scene.springs
        pairs = np.zeros((0, 2), np.int64) if springs is None else np.asarray(springs.pairs, np.int64)
        rest = np.zeros(0) if springs is None else np.asarray(springs.rest_length, np.float64)
        self._scene_arrays = (pairs, rest, np.asarray(scene.pinned, np.bool_), np.asarray(scene.mass, np.float64))
        self._meta = {"format": RECORDING_FORMAT, "version": RECORDING_VERSION, **meta,
                      "particles": self._particles, "springs": len(pairs), "handle": scene.handle,
                      "start_time": start_time}
        self._frame = np.zeros((), frame_dtype(self._particles))
        self._frame_header = _npy_header(self._frame)
        self._file = None
        self._frames_start = 0  # the offset of the first frame
        self._times = array("d")  # each frame's time, in the file's order

    @property
    def frame_bytes(self) -> int:
        return len(self._frame_header) + self._frame.nbytes

    def open(self) -> None:
        """Create the file and write the scene; RecordingError naming ``record`` and the path if it cannot be."""
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 -- kept open for the run, closed by close()
            np.save(self._file, np.array(json.dumps(self._meta)), allow_pickle=False)
            for value in self._scene_arrays:
                np.save(self._file, value, allow_pickle=False)
            self._file.flush()
            self._frames_start = self._file.tell()
        except (OSError, ValueError) as error:
            self.close()
            raise RecordingError(f"`record` = {self.path!r:.300} cannot be written: {_reason(error)}; name a file "
                                 "in an existing folder you may write to, or '' for no recording") from None

    def write(self, time: float, x: np.ndarray, v: np.ndarray) -> None:
        """Append the frame at ``time`` (``x``, ``v``: shape (3 n,)), flushed; frames at or after ``time`` go first.

        On failure (disk full) the file is left as it was before the call and RecordingError is raised.
        """
        if self._file is None:
            raise RecordingError(f"`record` = {self.path!r:.300}: the recording is closed")
        times = self._times
        kept = len(times)
        if kept and times[-1] >= time - SAME_TIME * abs(time):
            kept = bisect_left(times, time - SAME_TIME * abs(time))
        frame = self._frame
        if x.size != frame["x"].size or v.size != frame["v"].size:  # (.flat would repeat a short vector silently)
            raise RecordingError(f"`record` = {self.path!r:.300}: a frame of {x.size} positions and {v.size} "
                                 f"velocities, not the scene's {frame['x'].size}")
        frame["time"] = time
        frame["x"].flat = x
        frame["v"].flat = v
        end = self._frames_start + kept * self.frame_bytes
        try:
            if kept < len(times):
                self._file.seek(end)
                self._file.truncate()
            self._file.write(self._frame_header)
            self._file.write(frame.tobytes())
            self._file.flush()
        except OSError as error:
            self._undo(end)
            raise RecordingError(f"`record` = {self.path!r:.300}: the frame at t = {time!r} s could not be "
                                 f"written ({_reason(error)}); the file holds the frames before it") from None
        del times[kept:]
        times.append(time)

    def _undo(self, end: int) -> None:
        """Cut the file back to ``end`` (a partly written frame); the frames kept stay readable."""
        try:
            self._file.seek(end)
            self._file.truncate()
            self._file.flush()
        except (OSError, ValueError):  # the reader ignores a partial last frame
            pass
        self._times = self._times[:(end - self._frames_start) // self.frame_bytes]

    def close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError:  # (everything was flushed after each frame)
                pass
            self._file = None

    @property
    def closed(self) -> bool:
        return self._file is None


def _reason(error: Exception) -> str:
    return error.strerror if isinstance(error, OSError) and error.strerror else str(error)


class Recording(NamedTuple):
    """A recording read back by :func:`load`.

    Attributes
    ----------
    times : ndarray, shape (frames,)
        s; the initial state first, then the end of each communication step.
    positions, velocities : ndarray, shape (frames, particles, 3)
        m, m/s.
    pairs : ndarray of int, shape (springs, 2)
    rest_length : ndarray, shape (springs,)
        m.
    pinned : ndarray of bool, shape (particles,)
    handle : int or None
        The particle the dragging force acts on.
    mass : ndarray, shape (particles,)
        kg.
    meta : dict
        The header (format, version, model, scene, particles, springs, start_time).
    """

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    pairs: np.ndarray
    rest_length: np.ndarray
    pinned: np.ndarray
    handle: int | None
    mass: np.ndarray
    meta: dict


def load(path, *, mmap: bool = False) -> Recording:
    """Read a recording written by the MassSpring FMU's ``record`` parameter.

    ``mmap``: positions and velocities as views of a read-only memory map (a long run of a large
    scene need not fit in memory). A partly written last frame (a host killed while writing it)
    is left out.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as file:
            try:
                meta = json.loads(str(np.load(file, allow_pickle=False)))
            except (ValueError, EOFError) as error:
                raise RecordingError(f"{path!r} is not a stiffspring recording: {error}") from None
            if not isinstance(meta, dict) or meta.get("format") != RECORDING_FORMAT:
                raise RecordingError(f"{path!r} is not a stiffspring recording (format {meta.get('format')!r})")
            if meta.get("version") != RECORDING_VERSION:
                raise RecordingError(f"{path!r} is a recording of version {meta.get('version')!r}; this reader "
                                     f"reads version {RECORDING_VERSION}")
            try:
                arrays = {name: np.load(file, allow_pickle=False).astype(dtype, copy=False)
                          for name, dtype in SCENE_ARRAYS}
            except (ValueError, EOFError) as error:
                raise RecordingError(f"{path!r}: its scene is incomplete ({error})") from None
            frames_start = file.tell()
            size = os.fstat(file.fileno()).st_size
    except OSError as error:
        raise RecordingError(f"recording {path!r} cannot be read: {_reason(error)}") from None
    particles = int(meta["particles"])
    frame = np.zeros((), frame_dtype(particles))
    header = _npy_header(frame)
    stored = np.dtype([("npy_header", f"V{len(header)}"), *((name, frame.dtype[name]) for name in frame.dtype.names)])
    count = (size - frames_start) // stored.itemsize
    if mmap and count:
        frames = np.memmap(path, dtype=stored, mode="r", offset=frames_start, shape=(count,))
    else:
        frames = np.fromfile(path, dtype=stored, count=count, offset=frames_start)
    if count and np.any(frames["npy_header"] != np.void(header)):
        raise RecordingError(f"{path!r}: its frames are not the frames of a recording of {particles} particles")
    handle = meta.get("handle")
    copy = (lambda values: values) if mmap else np.ascontiguousarray
    return Recording(times=np.array(frames["time"]), positions=copy(frames["x"]), velocities=copy(frames["v"]),
                     handle=None if handle is None else int(handle), meta=meta, **arrays)


def spring_strain(positions: np.ndarray, pairs: np.ndarray, rest_length: np.ndarray, *,
                  signed: bool = False) -> np.ndarray:
    """Each spring's strain at ``positions``: ``|l - L| / L``, or ``(l - L) / L`` if ``signed`` (L: its rest length).

    Parameters
    ----------
    positions : ndarray, shape (..., particles, 3)
        One frame, or several (the leading axes are kept).
    pairs : ndarray of int, shape (springs, 2)
    rest_length : ndarray, shape (springs,)
    signed : bool
        Keep the sign: negative where a spring is compressed (what a VTK export colours on a
        diverging scale); the default is the size of the stretch, which the animation colours.

    Returns
    -------
    ndarray, shape (..., springs)
        A spring of rest length 0 has no strain in this sense: its entry is its length, m.
    """
    ends = positions[..., pairs[:, 0], :] - positions[..., pairs[:, 1], :]
    length = np.linalg.norm(ends, axis=-1)
    stretched = rest_length > 0
    relative = (length - rest_length) / np.where(stretched, rest_length, 1.0)
    return np.where(stretched, relative if signed else np.abs(relative), length)


def strain(recording: Recording) -> np.ndarray:
    """Each spring's strain ``|l - L| / L`` in every frame, shape (frames, springs) (L: its rest length).

    A spring of rest length 0 has no strain in this sense: its entry is its length, m.
    """
    return spring_strain(recording.positions, recording.pairs, recording.rest_length)


__all__ = ["Recorder", "Recording", "RecordingError", "load", "strain", "spring_strain", "frame_dtype",
           "RECORDING_FORMAT", "RECORDING_VERSION"]

"""Reading a run the MassSpring FMU recorded (its ``record`` parameter): ``load(path)``.

The format (a stream of NPY arrays: the scene once, then one frame per communication step) and its
writer live in :mod:`fmu_src.recording`, which the FMU carries; this is the user's entry point::

    from stiffspring.recording import load
    run = load("cloth.npys")
    run.times, run.positions          # shape (frames,), (frames, particles, 3)

See docs/scenes.md, "Recording and animating a run".
"""

from __future__ import annotations

from fmu_src.recording import Recording, RecordingError, load, spring_strain, strain

__all__ = ["Recording", "RecordingError", "load", "spring_strain", "strain"]

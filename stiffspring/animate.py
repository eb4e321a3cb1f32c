"""Draw a recorded MassSpring run moving: ``animate FILE --out movie.gif|mp4 [--fps N] [--every K]``.

FILE is what the FMU's ``record`` parameter wrote (:mod:`stiffspring.recording`). Every spring is a
line coloured by its strain ``|l - L| / L`` (L: its rest length, from the recording) on one scale
for the whole run; pinned particles are black squares, the handle a red dot, the time in the title.

The view: a scene that stays in a plane for the whole run (a chain dragged in x, hanging along z)
is drawn in that plane, its axes to scale; any other (a cloth falling) in 3-D, with the axes' box
in proportion to the run's extent. A GIF is written with Pillow (matplotlib's PillowWriter), an mp4
with ffmpeg (FFMpegWriter): the one on PATH (or at matplotlib's ``animation.ffmpeg_path``), else the
one the package imageio-ffmpeg ships (in the ``plot`` extra), so an mp4 needs no program installed.

Run as ``python -m stiffspring.animate FILE --out X``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from stiffspring.recording import Recording, RecordingError, load, strain

#: An axis whose extent over the whole run is below this fraction of the largest is flat: the
#: scene is drawn in the plane of the other two (a chain dragged in x keeps y = 0 to round-off).
FLAT_FRACTION = 1e-3
#: Free particles are drawn as dots up to this many (a chain's beads; a cloth's 10^4 would hide its springs).
MAX_DOTS = 200
#: Figure size, inches, and resolution, dots per inch (480 x 400 pixels: a GIF of 100 frames stays near 1 MB).
FIGURE_SIZE, DPI = (6.0, 5.0), 80
AXIS_NAMES = "xyz"
#: The top of the colour scale: this percentile of every spring's strain over the run (higher ones take its colour).
STRAIN_PERCENTILE = 99.5


def frames_to_draw(count: int, every: int) -> range:
    """The frames drawn: every ``every``-th from the first."""
    return range(0, count, every)


def plane_axes(positions: np.ndarray) -> tuple[int, int] | None:
    """The two axes a run stays in (the flat third's extent below FLAT_FRACTION of the largest), or None.

    ``positions``: shape (frames, particles, 3).
    """
    extent = positions.max(axis=(0, 1)) - positions.min(axis=(0, 1))
    flat = np.flatnonzero(extent <= FLAT_FRACTION * extent.max())
    if extent.max() == 0 or flat.size == 0:
        return None
    kept = [axis for axis in range(3) if axis != flat[0]]
    return kept[0], kept[1]


def _bounds(positions: np.ndarray, margin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    low, high = positions.min(axis=(0, 1)), positions.max(axis=(0, 1))
    pad = margin * max(float((high - low).max()), 1e-9)
    return low - pad, high + pad


def ffmpeg_program(out: Path) -> str:
    """The ffmpeg program to write ``out`` with; RecordingError naming both places looked in when there is none.

    First matplotlib's ``animation.ffmpeg_path`` (by default `ffmpeg` on PATH: a program the user
    chose, perhaps with more codecs), else the binary the package imageio-ffmpeg ships.
    """
    import matplotlib

    found = shutil.which(matplotlib.rcParams["animation.ffmpeg_path"])
    if found is not None:
        return found
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except ImportError:
        missing = "the package imageio-ffmpeg is not installed"
    except RuntimeError:  # (installed, but no binary for this platform, and none at IMAGEIO_FFMPEG_EXE)
        missing = "the package imageio-ffmpeg found none"
    raise RecordingError(f"writing {str(out)!r} (mp4) needs the program `ffmpeg`: none on PATH, and {missing}; "
                         "pip install imageio-ffmpeg (or 'stiffspring[plot]'), install ffmpeg, or write a .gif")


def animate(recording: Recording, out: Path, *, fps: float = 25.0, every: int = 1) -> int:
    """Write the animation of ``recording`` to ``out`` (.gif or .mp4); returns the number of frames written."""
    # (imported here: the reader is usable without matplotlib, which is the `plot` extra)
    from matplotlib import animation, colormaps, rc_context
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    suffix = out.suffix.lower()
    settings = {}  # matplotlib's rcParams for this call only: the caller's stay as they were
    if suffix == ".gif":
        writer = animation.PillowWriter(fps=fps)
    elif suffix == ".mp4":
        settings["animation.ffmpeg_path"] = ffmpeg_program(out)
        writer = animation.FFMpegWriter(fps=fps)
    else:
        raise RecordingError(f"`--out` = {str(out)!r}: the animation is written as .gif or .mp4, by its suffix")
    positions, pairs = recording.positions, recording.pairs
    if len(recording.times) == 0:
        raise RecordingError("the recording holds no frame")
    strains = strain(recording)
    # (one scale for the run, robust to a few outliers: the pinned corners' springs of a cloth stretch
    # ten times more than the rest, and would leave every other spring the colour of zero)
    top = float(np.percentile(strains, STRAIN_PERCENTILE)) if strains.size else 0.0
    norm = Normalize(0.0, max(top, 1e-12))
    cmap = colormaps["viridis"]
    plane = plane_axes(positions)
    axes_shown = plane if plane is not None else (0, 1, 2)
    low, high = _bounds(positions)
    pinned = np.flatnonzero(recording.pinned)
    free = np.flatnonzero(~recording.pinned)
    dots = free if len(free) <= MAX_DOTS else free[:0]
    handle = [] if recording.handle is None else [recording.handle]

    figure = Figure(figsize=FIGURE_SIZE)
    if plane is None:
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        axes = figure.add_subplot(projection="3d")
        axes.set_box_aspect(tuple(np.maximum(high - low, 1e-3 * (high - low).max())))
        lines = Line3DCollection([], cmap=cmap, norm=norm, linewidths=1.0)
    else:
        axes = figure.add_subplot()
        axes.set_aspect("equal")
        lines = LineCollection([], cmap=cmap, norm=norm, linewidths=1.5)
    axes.add_collection(lines)
    colorbar = figure.colorbar(lines, ax=axes, shrink=0.8, extend="max")
    colorbar.set_label("strain |l - L| / L")

    def scatter(indices, **style):
        start = positions[0, indices][:, list(axes_shown)].T
        return axes.scatter(*start, **style)

    markers = [(dots, scatter(dots, s=6, color="0.3")),
               (pinned, scatter(pinned, s=30, marker="s", color="black", label="pinned")),
               (handle, scatter(handle, s=40, color="red", label="handle"))]
    figure.legend(loc="upper left", fontsize="small")  # (outside the axes: over no particle)
    # (after the scatters, which would autoscale the axes to the first frame)
    for axis, name in zip(axes_shown, ("x", "y", "z")):
        getattr(axes, f"set_{name}lim")(low[axis], high[axis])
        getattr(axes, f"set_{name}label")(f"{AXIS_NAMES[axis]} (m)")
    scene = recording.meta.get("scene", "")
    drawn = frames_to_draw(len(recording.times), every)
    with rc_context(settings), writer.saving(figure, str(out), dpi=DPI):
        for frame in drawn:
            shown = positions[frame][:, list(axes_shown)]
            lines.set_segments(np.stack([shown[pairs[:, 0]], shown[pairs[:, 1]]], axis=1))
            lines.set_array(strains[frame])
            for indices, artist in markers:
                points = shown[indices]
                if plane is None:
                    artist._offsets3d = tuple(points.T)
                else:
                    artist.set_offsets(points)
            axes.set_title(f"{scene}   t = {recording.times[frame]:.3f} s")
            writer.grab_frame()
    return len(drawn)


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def parser() -> argparse.ArgumentParser:
    commands = argparse.ArgumentParser(
        prog="stiffspring animate",
        description="Draw a run the MassSpring FMU recorded (its `record` parameter): springs coloured by strain, "
                    "pinned particles and the handle marked, the time in the title.")
    commands.add_argument("file", type=Path, help="the recording the FMU wrote")
    commands.add_argument("--out", type=Path, required=True,
                          help="the animation to write: .gif (Pillow) or .mp4 (ffmpeg: the one on PATH, else "
                               "imageio-ffmpeg's)")
    commands.add_argument("--fps", type=positive_float, default=25.0, help="frames per second (default 25)")
    commands.add_argument("--every", type=positive_int, default=1,
                          help="draw every K-th recorded frame, from the first (default 1: all)")
    return commands


def main(argv: list[str] | None = None) -> int:
    """``stiffspring animate``: 0 when the animation was written, 1 with a message on stderr when not."""
    arguments = parser().parse_args(argv)
    try:
        recording = load(arguments.file)
        count = animate(recording, arguments.out, fps=arguments.fps, every=arguments.every)
    except RecordingError as error:
        print(f"stiffspring animate: {error}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as error:  # (matplotlib is the `plot` extra)
        print(f"stiffspring animate needs the package {error.name!r}: pip install 'stiffspring[plot]'",
              file=sys.stderr)
        return 1
    print(f"{arguments.out}: {count} frames of {len(recording.times)} recorded, t = {recording.times[0]:g} to "
          f"{recording.times[frames_to_draw(len(recording.times), arguments.every)[-1]]:g} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

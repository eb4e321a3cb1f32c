"""`stiffspring.animate`: a recorded run drawn as a GIF or an mp4 of the frames asked for, the view chosen from
the run; an mp4 written with imageio-ffmpeg's program where no ffmpeg is on PATH, refused naming both where
neither is."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import imageio_ffmpeg
import matplotlib
import numpy as np
import pytest
from PIL import Image

from fmu_src.mass_spring import MassSpring
from stiffspring import animate
from stiffspring.recording import load
from tests.helpers import initialized

ROOT = Path(__file__).resolve().parents[1]
STEPS = 7


def recorded(path: Path, scene: str, **values) -> Path:
    """A run of ``scene`` recorded in-process: the initial state and STEPS steps of 0.01 s."""
    slave = initialized(MassSpring, instance_name="animated", scene=scene, record=str(path), h=0.005, **values)
    for step in range(STEPS):
        assert slave.do_step(step * 0.01, 0.01), slave.log_queue[-1].msg
    slave.terminate()
    return path


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> Path:
    return recorded(tmp_path_factory.mktemp("chain") / "chain.npys", "chain:6", fx=2.0)


@pytest.fixture(scope="module")
def cloth(tmp_path_factory) -> Path:
    return recorded(tmp_path_factory.mktemp("cloth") / "cloth.npys", "cloth:4")


@pytest.mark.parametrize("every", [1, 3])
@pytest.mark.parametrize("run", ["chain", "cloth"])
def test_the_gif_has_one_frame_per_frame_drawn(request, tmp_path, run, every):
    out = tmp_path / "movie.gif"
    assert animate.main([str(request.getfixturevalue(run)), "--out", str(out), "--every", str(every)]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == math.ceil((STEPS + 1) / every)


def test_a_chain_dragged_in_its_plane_is_drawn_in_that_plane_and_a_cloth_in_3d(chain, cloth):
    assert animate.plane_axes(load(chain).positions) == (0, 2)  # x and z: the chain hangs along z, dragged in x
    assert animate.plane_axes(load(cloth).positions) is None


@pytest.fixture
def no_ffmpeg_on_path(tmp_path, monkeypatch):
    """PATH a folder without ffmpeg (as on a clean machine), and no IMAGEIO_FFMPEG_EXE."""
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("IMAGEIO_FFMPEG_EXE", raising=False)


def mp4_of(chain: Path, out: Path, every: int = 1) -> Path:
    assert animate.main([str(chain), "--out", str(out), "--every", str(every)]) == 0
    return out


def test_without_ffmpeg_on_path_the_mp4_is_an_mp4_file(chain, tmp_path, no_ffmpeg_on_path):
    """An ISO base media file: its first box, at bytes 4 to 8, is 'ftyp'."""
    assert mp4_of(chain, tmp_path / "movie.mp4").read_bytes()[4:8] == b"ftyp"


@pytest.mark.parametrize("every", [1, 3])
def test_the_mp4_has_one_frame_per_frame_drawn(chain, tmp_path, no_ffmpeg_on_path, every):
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(mp4_of(chain, tmp_path / "movie.mp4", every)))
    assert frames == math.ceil((STEPS + 1) / every)


def test_the_mp4_leaves_matplotlibs_ffmpeg_path_as_it_was(chain, tmp_path, no_ffmpeg_on_path):
    before = matplotlib.rcParams["animation.ffmpeg_path"]
    mp4_of(chain, tmp_path / "movie.mp4")
    assert matplotlib.rcParams["animation.ffmpeg_path"] == before


def test_an_ffmpeg_on_path_is_chosen_before_imageio_ffmpegs(tmp_path, no_ffmpeg_on_path):
    program = tmp_path / "ffmpeg"
    program.write_text("#!/bin/sh\n")
    program.chmod(0o755)
    assert animate.ffmpeg_program(tmp_path / "movie.mp4") == str(program)


def no_binary():
    raise RuntimeError("No ffmpeg exe could be found.")


@pytest.mark.parametrize("case", ["not installed", "no binary"])
def test_mp4_without_any_ffmpeg_is_refused_naming_both(chain, tmp_path, no_ffmpeg_on_path, monkeypatch, capsys,
                                                       case):
    if case == "not installed":
        monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # (import imageio_ffmpeg raises ImportError)
    else:
        monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", no_binary)
    assert animate.main([str(chain), "--out", str(tmp_path / "movie.mp4")]) == 1
    error = capsys.readouterr().err
    assert "`ffmpeg`: none on PATH" in error and "imageio-ffmpeg" in error
    assert not (tmp_path / "movie.mp4").exists()


def test_another_suffix_is_refused_naming_the_two_written(chain, tmp_path, capsys):
    assert animate.main([str(chain), "--out", str(tmp_path / "movie.avi")]) == 1
    assert ".gif or .mp4" in capsys.readouterr().err


def test_a_file_that_is_not_a_recording_is_refused_naming_it(tmp_path, capsys):
    path = tmp_path / "other.npy"
    np.save(path, np.arange(3))
    assert animate.main([str(path), "--out", str(tmp_path / "movie.gif")]) == 1
    assert "other.npy" in capsys.readouterr().err


def test_the_module_runs_as_a_program(chain, tmp_path):
    out = tmp_path / "movie.gif"
    done = subprocess.run([sys.executable, "-m", "stiffspring.animate", str(chain), "--out", str(out),
                           "--every", "2", "--fps", "10"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "4 frames of 8 recorded" in done.stdout
    with Image.open(out) as gif:
        assert gif.n_frames == 4 and gif.info["duration"] == 100  # ms per frame at 10 frames per second


def test_the_stiffspring_command_animates(chain, tmp_path, capsys):
    from stiffspring.cli import main

    out = tmp_path / "movie.gif"
    assert main(["animate", str(chain), "--out", str(out), "--every", "4"]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == 2

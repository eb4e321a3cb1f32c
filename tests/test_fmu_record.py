"""MassSpring's `record` parameter: the recorded frames are the run's states (through fmpy, against the FMU
state and the library), an unwritable path is refused at initialization naming it, and neither a refused
step, a restored state, fmi2Terminate, fmi2FreeInstance nor fmi2Reset loses or corrupts what was written."""

from __future__ import annotations

import contextlib

import json

import numpy as np
import pytest

import integrator as lib
from fmu_src.mass_spring import MassSpring
from fmu_src.recording import SCENE_ARRAYS, Recorder
from integrator.model.builders import load_scene
from stiffspring.fmu_host import FMI_ERROR
from stiffspring.recording import RecordingError, load
from tests import helpers
from tests.fmu_driver import Driven

SIZES = [0.01, 0.02, 0.005, 0.01]
#: The scene and drag of the runs compared (as tests/test_fmu_mass_spring.py's library_chain_run).
CHAIN, H, DRAG = 12, 2e-3, (0.3, 0.0, -1.0)


def chain_values(path, **values) -> dict:
    return dict(scene=f"chain:{CHAIN}", h=H, fx=DRAG[0], fz=DRAG[2], record=str(path), **values)


@contextlib.contextmanager
def recording_chain(unzipped, path, **values):
    """The chain recording to ``path``, initialized; closed (terminate, free) at the end of the block."""
    fmu = Driven(unzipped, start_values=chain_values(path, **values))
    try:
        yield fmu
    finally:
        fmu.close()


def library_states(sizes) -> list:
    """The library's chain from its initial state, after each step of ``sizes`` (the initial state first)."""
    setup = load_scene(f"chain:{CHAIN}")
    system = lib.MassSpringSystem(setup.scene)
    states = [system.initial_state(setup.positions)]
    for size in sizes:
        states.append(lib.advance(system.bind(DRAG), states[-1], lib.LinearizedImplicitEuler(), size, H).state)
    return states


def state_x_v(fmu: Driven) -> tuple[np.ndarray, np.ndarray]:
    state = json.loads(fmu.serialized_state())["internal"]["state"]
    return np.reshape(state["x"], (-1, 3)), np.reshape(state["v"], (-1, 3))


def test_the_recorded_frames_are_the_fmu_states_of_the_run(mass_spring_unzipped, tmp_path):
    path = tmp_path / "chain.npys"
    with recording_chain(mass_spring_unzipped, path) as fmu:
        states = [state_x_v(fmu)]
        for size in SIZES:
            assert fmu.step(size), fmu.refusals
            states.append(state_x_v(fmu))
    run = load(path)
    np.testing.assert_array_equal(run.times, np.cumsum([0.0, *SIZES]))
    np.testing.assert_array_equal(run.positions, [x for x, _ in states])
    np.testing.assert_array_equal(run.velocities, [v for _, v in states])


def test_the_recorded_frames_are_the_librarys_states(mass_spring_unzipped, tmp_path):
    path = tmp_path / "chain.npys"
    with recording_chain(mass_spring_unzipped, path) as fmu:
        assert all(fmu.step(size) for size in SIZES), fmu.refusals
    run, states = load(path), library_states(SIZES)
    np.testing.assert_allclose(run.positions, [state.x.reshape(-1, 3) for state in states], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(run.velocities, [state.v.reshape(-1, 3) for state in states], rtol=1e-12,
                               atol=1e-13)


def test_the_recording_holds_the_scene_to_draw_it(mass_spring_unzipped, tmp_path):
    path = tmp_path / "cloth.npys"
    Driven(mass_spring_unzipped, start_values={"scene": "cloth:4", "record": str(path)}).close()
    scene = load_scene("cloth:4").scene
    run = load(path)
    np.testing.assert_array_equal(run.pairs, scene.springs.pairs)
    np.testing.assert_array_equal(run.rest_length, scene.springs.rest_length)
    np.testing.assert_array_equal(run.pinned, scene.pinned)
    np.testing.assert_array_equal(run.mass, scene.mass)
    assert run.handle == scene.handle and run.meta["scene"] == "cloth:4" and run.positions.shape == (1, 16, 3)


def unwritable_paths(tmp_path) -> dict:
    (tmp_path / "a_file").write_text("")
    paths = {"missing folder": tmp_path / "no_such_folder" / "run.npys",
             "a folder": tmp_path,
             "below a file": tmp_path / "a_file" / "run.npys"}
    return paths  # (a folder without write permission is no test where CI runs as root, who writes anywhere)


@pytest.mark.parametrize("case", ["missing folder", "a folder", "below a file"])
def test_an_unwritable_path_is_refused_at_initialization_naming_record_and_the_path(mass_spring_unzipped,
                                                                                     tmp_path, case):
    paths = unwritable_paths(tmp_path)
    fmu = Driven(mass_spring_unzipped, start_values=chain_values(paths[case]))
    try:
        refusal = next(m for m in fmu.messages if "initialization refused" in m.text)
        assert refusal.status == FMI_ERROR
        assert f"`record` = {str(paths[case])!r} cannot be written" in refusal.text, refusal.text
        assert not fmu.step(0.01)
    finally:
        fmu.close()


def test_a_refused_step_records_nothing_and_the_file_stays_readable(mass_spring_unzipped, tmp_path):
    path = tmp_path / "chain.npys"
    with recording_chain(mass_spring_unzipped, path) as fmu:
        assert fmu.step(0.01) and fmu.step(0.01)
        before = path.read_bytes()
        fmu.set("fx", float("nan"))
        assert not fmu.step(0.01)
        assert path.read_bytes() == before
        np.testing.assert_array_equal(load(path).times, [0.0, 0.01, 0.02])
        fmu.set("fx", DRAG[0])
        assert fmu.step(0.01), fmu.refusals
        np.testing.assert_array_equal(load(path).times, [0.0, 0.01, 0.02, 0.03])


def test_terminate_and_free_leave_a_complete_file(mass_spring_unzipped, tmp_path):
    path = tmp_path / "chain.npys"
    fmu = Driven(mass_spring_unzipped, start_values=chain_values(path))
    try:
        assert all(fmu.step(size) for size in SIZES)
        handle = [fmu.get(name) for name in ("x", "y", "z")]
        fmu.fmu.terminate()
        run = load(path)
        assert len(run.times) == len(SIZES) + 1
        np.testing.assert_array_equal(run.positions[-1, run.handle], handle)
    finally:
        fmu.fmu.freeInstance()
    assert load(path).positions.tobytes() == run.positions.tobytes()


def test_a_reset_keeps_the_file_until_the_instance_is_initialized_again(mass_spring_unzipped, tmp_path):
    path = tmp_path / "chain.npys"
    with recording_chain(mass_spring_unzipped, path) as fmu:
        assert all(fmu.step(size) for size in SIZES)
        fmu.fmu.reset()
        assert len(load(path).times) == len(SIZES) + 1
        fmu.initialize(chain_values(path), start_time=1.0)  # a new run: a new file
        np.testing.assert_array_equal(load(path).times, [1.0])


def test_a_restored_state_replaces_the_frames_from_its_time_on(mass_spring_unzipped, tmp_path):
    """The recording is the history that led to the state and onward: times strictly increasing."""
    path = tmp_path / "chain.npys"
    with recording_chain(mass_spring_unzipped, path) as fmu:
        assert fmu.step(0.01) and fmu.step(0.01)
        saved, saved_at = fmu.serialized_state(), fmu.time
        assert fmu.step(0.01) and fmu.step(0.01)
        straight = load(path)
        fmu.restore_serialized(saved, saved_at)
        np.testing.assert_array_equal(load(path).times, [0.0, 0.01, 0.02])
        assert fmu.step(0.01) and fmu.step(0.01)
    run = load(path)
    np.testing.assert_array_equal(run.times, straight.times)
    np.testing.assert_array_equal(run.positions, straight.positions)  # (a restored instance continues bit for bit)


# -- in-process: the slave and the format --------------------------------------------------------
def initialized(**values) -> MassSpring:
    return helpers.initialized(MassSpring, instance_name="recorded", **values)


def test_no_recording_costs_no_recorder():
    slave = initialized(scene="chain:3")
    assert slave.do_step(0.0, 0.01)
    assert slave._recorder is None


def test_a_restored_state_keeps_the_instances_own_record(tmp_path):
    recording = initialized(scene="chain:3", record=str(tmp_path / "a.npys"))
    assert recording.do_step(0.0, 0.01)
    plain = initialized(scene="chain:3")
    plain._set_fmu_state(recording._get_fmu_state())
    assert plain._restore_refused is None and plain.record == "" and plain._recorder is None
    other = initialized(scene="chain:3", record=str(tmp_path / "b.npys"))
    other._set_fmu_state(recording._get_fmu_state())
    assert other.record == str(tmp_path / "b.npys")
    np.testing.assert_array_equal(load(tmp_path / "b.npys").times, [0.0, 0.01])  # its frame 0, then the state's


def test_a_frame_that_cannot_be_written_refuses_the_step_and_leaves_the_file_as_it_was(tmp_path, monkeypatch):
    path = tmp_path / "chain.npys"
    slave = initialized(scene="chain:3", record=str(path))
    assert slave.do_step(0.0, 0.01)
    before, x_before = path.read_bytes(), slave._state.x.copy()
    file = slave._recorder._file
    real_write = file.write

    def disk_full_after_some_bytes(data):
        real_write(bytes(data)[:10])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(file, "write", disk_full_after_some_bytes, raising=False)
    assert not slave.do_step(0.01, 0.01)
    assert "No space left on device" in slave.log_queue[-1].msg and str(path) in slave.log_queue[-1].msg
    assert path.read_bytes() == before
    np.testing.assert_array_equal(slave._state.x, x_before)
    monkeypatch.undo()
    assert slave.do_step(0.01, 0.01)
    np.testing.assert_array_equal(load(path).times, [0.0, 0.01, 0.02])


def test_the_reader_leaves_out_a_partly_written_last_frame(tmp_path):
    path = tmp_path / "chain.npys"
    slave = initialized(scene="chain:3", record=str(path))
    assert slave.do_step(0.0, 0.01)
    with open(path, "ab") as file:
        file.write(path.read_bytes()[-100:])
    np.testing.assert_array_equal(load(path).times, [0.0, 0.01])


def test_every_array_of_the_recording_reads_with_plain_numpy(tmp_path):
    """The format is a stream of NPY arrays: successive np.load calls on one open file."""
    path = tmp_path / "chain.npys"
    slave = initialized(scene="chain:3", record=str(path))
    assert slave.do_step(0.0, 0.01)
    with open(path, "rb") as file:
        meta = json.loads(str(np.load(file)))
        scene = [np.load(file) for _ in SCENE_ARRAYS]
        frames = [np.load(file) for _ in range(2)]
    assert meta["format"] == "stiffspring-recording" and meta["particles"] == 3
    assert [array.shape for array in scene] == [(2, 2), (2,), (3,), (3,)]
    assert frames[1]["time"] == 0.01 and frames[1]["x"].shape == (3, 3)


def test_a_file_that_is_not_a_recording_is_refused_naming_it(tmp_path):
    path = tmp_path / "other.npy"
    np.save(path, np.arange(3))
    with pytest.raises(RecordingError, match="other.npy"):
        load(path)


def test_a_recorder_without_a_scene_file_refuses_to_write(tmp_path):
    recorder = Recorder(str(tmp_path / "x.npys"), load_scene("chain:3").scene, start_time=0.0, meta={})
    with pytest.raises(RecordingError, match="closed"):
        recorder.write(0.0, np.zeros(9), np.zeros(9))


def test_a_frame_of_another_size_than_the_scenes_is_refused_not_repeated(tmp_path):
    path = tmp_path / "x.npys"
    recorder = Recorder(str(path), load_scene("chain:3").scene, start_time=0.0, meta={})
    recorder.open()
    with pytest.raises(RecordingError, match="6 positions and 6 velocities, not the scene's 9"):
        recorder.write(0.0, np.zeros(6), np.zeros(6))  # (a 2-D scene's vector: .flat would repeat it)
    recorder.close()

"""The MassSpring FMU through fmpy: scenes, solve paths, agreement with the library, refusals."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from fmpy.validation import validate_fmu

import integrator as lib
from integrator.model.builders import load_scene, max_strain
from tests.fmu_driver import Driven

ROOT = Path(__file__).resolve().parents[1]


def test_fmpy_validate_finds_no_problem(fmu_dir):
    assert validate_fmu(str(fmu_dir / "MassSpring.fmu")) == []


@pytest.mark.parametrize("scene, h, path", [
    ("particle_on_line", 1e-3, "closed_form"),
    ("chain:10", 1e-3, "compiled_block_tridiagonal"),
    ("cloth:4", 1e-2, "compiled_dense"),
    ("chain:60", 1e-3, "compiled_block_tridiagonal"),
    ("cloth:6", 1e-2, "compiled_banded"),
    ("cloth:8", 1e-2, "compiled_banded"),  # (SuperLU on the numpy path: a band of 101)
    ("cloth:20", 1 / 60, "compiled_cg_definite_jacobian"),
    ("cloth:40", 1e-3, "compiled_cg_definite_jacobian"),  # 9 202 springs
    ("cloth:40", 1 / 60, "cg_amg_definite_jacobian"),  # (stiff at this step: tau^2 k / m = 444, multigrid)
])
def test_each_scene_reports_its_solve_path(mass_spring_unzipped, scene, h, path):
    fmu = Driven(mass_spring_unzipped, start_values=dict(scene=scene, h=h, fy=0.5))
    try:
        assert fmu.step(0.02), fmu.refusals
        assert fmu.get("solver_path") == path
        assert fmu.get("substeps") == lib.substep_count(0.02, h)
    finally:
        fmu.close()


def library_chain_run(n, sizes, *, h, drag):
    setup = load_scene(f"chain:{n}")
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    handle = setup.scene.handle
    zs = []
    for size in sizes:
        state = lib.advance(system.bind(drag), state, lib.LinearizedImplicitEuler(), size, h).state
        zs.append(state.x[3 * handle + 2])
    return zs


def test_fmu_chain_equals_the_library(mass_spring_unzipped):
    sizes = [0.01, 0.02, 0.005, 0.01]
    fmu = Driven(mass_spring_unzipped, start_values=dict(scene="chain:12", h=2e-3, fx=0.3, fz=-1.0))
    try:
        zs = [fmu.step(size) and fmu.get("z") for size in sizes]
    finally:
        fmu.close()
    np.testing.assert_allclose(zs, library_chain_run(12, sizes, h=2e-3, drag=(0.3, 0.0, -1.0)), rtol=1e-13)


def library_chain_scene_outputs(n, sizes, *, h, drag):
    """``(kinetic, potential, max_strain)`` of the library's chain after each step of ``sizes``."""
    setup = load_scene(f"chain:{n}")
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    outputs = []
    for size in sizes:
        state = lib.advance(system.bind(drag), state, lib.LinearizedImplicitEuler(), size, h).state
        outputs.append((*system.energy(state), max_strain(setup.scene, state.x.reshape(-1, 3))))
    return outputs


def test_the_scene_outputs_are_those_of_the_last_state_also_when_earlier_steps_were_not_read(mass_spring_unzipped):
    """The energies and the strain are computed when read (a host reading only the handle does not pay for them):
    read after some steps and not after others, each read is the state's of that step."""
    sizes = [0.01, 0.02, 0.005, 0.01, 0.01]
    read_after = [True, False, False, True, True]
    fmu = Driven(mass_spring_unzipped, start_values=dict(scene="chain:12", h=2e-3, fx=0.3, fz=-1.0))
    try:
        read = []
        for size, reading in zip(sizes, read_after):
            assert fmu.step(size), fmu.refusals
            if reading:
                read.append([fmu.get(name) for name in ("kinetic_energy", "potential_energy", "max_strain")])
    finally:
        fmu.close()
    expected = [row for row, reading in zip(library_chain_scene_outputs(12, sizes, h=2e-3, drag=(0.3, 0.0, -1.0)),
                                            read_after) if reading]
    np.testing.assert_allclose(read, expected, rtol=1e-12)


def test_particle_scene_matches_particle_on_line_order_2(mass_spring_unzipped, particle_unzipped):
    spring = Driven(mass_spring_unzipped, instance_name="ms", start_values=dict(scene="particle_on_line", h=1e-3, fy=3.0))
    particle = Driven(particle_unzipped, instance_name="pol", start_values=dict(order=2, k=1000.0, h=1e-3, fy=3.0))
    try:
        for _ in range(5):
            assert spring.step(0.01) and particle.step(0.01)
            assert spring.get("y") == pytest.approx(particle.get("y"), rel=1e-14)
    finally:
        spring.close()
        particle.close()


def test_a_json_scene_file_runs(mass_spring_unzipped, tmp_path):
    path = tmp_path / "pendulum.json"
    path.write_text(json.dumps({"particles": {"position": [[0, 0, 0], [0, 0, -1]], "mass": [1, 2], "pinned": [0]},
                                "springs": {"pairs": [[0, 1]], "stiffness": 1e4, "rest_length": None},
                                "gravity": [0, 0, -9.81], "handle": 1}))
    fmu = Driven(mass_spring_unzipped, start_values=dict(scene=str(path), h=1e-3))
    try:
        for _ in range(200):
            assert fmu.step(0.01)
        # hangs at the rest length stretched by its weight: 2 * 9.81 / 1e4 (kinetic energy damped out numerically)
        assert fmu.get("z") == pytest.approx(-1.0 - 2 * 9.81 / 1e4, abs=5e-5)
    finally:
        fmu.close()


def test_stiffness_parameter_overrides_the_scene(mass_spring_unzipped):
    soft = Driven(mass_spring_unzipped, instance_name="soft", start_values=dict(scene="chain:5", k=0.0))
    stiff = Driven(mass_spring_unzipped, instance_name="stiff", start_values=dict(scene="chain:5", k=1e5))
    try:
        assert soft.step(0.05) and stiff.step(0.05)
        assert stiff.get("max_strain") < soft.get("max_strain") / 10
    finally:
        soft.close()
        stiff.close()


@pytest.mark.parametrize("start_values, expected", [
    (dict(scene="cloth:1"), ["cloth:W needs W >= 2"]),
    (dict(scene="/no/such/scene.json"), ["neither a built-in scene", "nor a file"]),
    (dict(k=-1.0), ["`k`", "-1.0"]),
    (dict(method="leapfrog"), ["`method`", "'leapfrog'"]),
    (dict(fz=float("nan")), ["`fz`", "nan"]),
    (dict(method="bdf2", tolerance=1e-3), ["`tolerance`", "'bdf2'", "no error estimate"]),
    (dict(tolerance=-1.0), ["`tolerance`", "-1.0"]),
], ids=["bad cloth", "missing file", "negative k", "unknown method", "nan input", "tolerance without estimate",
        "negative tolerance"])
def test_bad_input_is_refused(mass_spring_unzipped, start_values, expected):
    fmu = Driven(mass_spring_unzipped, start_values=start_values)
    try:
        assert not fmu.step(0.01)
        assert all(text in fmu.refusals[-1] for text in expected), fmu.refusals
    finally:
        fmu.close()


def test_malformed_scene_file_is_refused_naming_the_field(mass_spring_unzipped, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"particles": {"position": [[0, 0, 0]], "mass": -1}, "handle": 0}))
    fmu = Driven(mass_spring_unzipped, start_values=dict(scene=str(path)))
    try:
        assert not fmu.step(0.01)
        assert "`particles.mass` must be positive" in fmu.refusals[-1]
    finally:
        fmu.close()


def test_serialized_state_continues_bit_for_bit(mass_spring_unzipped):
    original = Driven(mass_spring_unzipped, instance_name="a", start_values=dict(scene="cloth:5", h=1e-2, fx=1.0))
    fresh = Driven(mass_spring_unzipped, instance_name="b", start_values=dict(scene="cloth:5"))
    try:
        original.run([0.02, 0.02])
        original.set("k", 2000.0)
        fresh.restore_serialized(original.serialized_state(), original.time)
        assert fresh.run([0.02] * 3) == original.run([0.02] * 3)
    finally:
        original.close()
        fresh.close()


def test_serialized_state_of_a_cg_scene_continues_bit_for_bit(mass_spring_unzipped):
    # cloth:20 takes a CG path (the numpy one's warm start is part of the state)
    original = Driven(mass_spring_unzipped, instance_name="cg-a", start_values=dict(scene="cloth:20", h=1 / 60))
    fresh = Driven(mass_spring_unzipped, instance_name="cg-b", start_values=dict(scene="cloth:20", h=1 / 60))
    try:
        original.run([1 / 60] * 2)
        assert original.get("solver_path") == "compiled_cg_definite_jacobian"
        fresh.restore_serialized(original.serialized_state(), original.time)
        assert fresh.run([1 / 60] * 2) == original.run([1 / 60] * 2)
    finally:
        original.close()
        fresh.close()


@pytest.mark.parametrize("method", ["extrapolated_euler", "rosenbrock"])
def test_serialized_state_of_an_adaptive_run_continues_bit_for_bit(mass_spring_unzipped, method):
    # the controller's proposal (step, order, error memory) travels in the state
    start = dict(scene="chain:8", h=0.01, fx=0.5, method=method, tolerance=1e-7)
    original = Driven(mass_spring_unzipped, instance_name=f"{method}-a", start_values=start)
    fresh = Driven(mass_spring_unzipped, instance_name=f"{method}-b", start_values=start)
    try:
        original.run([0.01] * 3)
        fresh.restore_serialized(original.serialized_state(), original.time)
        assert fresh.run([0.01] * 3) == original.run([0.01] * 3)
    finally:
        original.close()
        fresh.close()


def library_chain_states(n, sizes, *, h, drag, method, tolerance=0.0):
    setup = lib.load_scene(f"chain:{n}")
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    solver, proposal = lib.AutoSolver(), lib.StepProposal()
    zs = []
    for size in sizes:
        result = lib.advance(system.bind(drag), state, lib.make_method(method), size, h, solver=solver,
                             tolerance=tolerance, proposal=proposal)
        state, proposal = result.state, result.proposal
        zs.append(state.x[3 * setup.scene.handle + 2])
    return zs


@pytest.mark.parametrize("method, tolerance", [("trapezoidal", 0.0), ("sdirk2", 0.0), ("bdf2", 0.0),
                                               ("sdirk2", 1e-6), ("implicit_euler", 1e-5),
                                               ("extrapolated_euler", 0.0), ("extrapolated_euler", 1e-7),
                                               ("rosenbrock", 0.0), ("rosenbrock", 1e-7)])
def test_fmu_chain_equals_the_library_for_the_stiff_methods(mass_spring_unzipped, method, tolerance):
    sizes = [0.01, 0.02, 0.005, 0.01]
    fmu = Driven(mass_spring_unzipped, start_values=dict(scene="chain:12", h=2e-3, fx=0.3, fz=-1.0,
                                                         method=method, tolerance=tolerance))
    try:
        zs = [fmu.step(size) and fmu.get("z") for size in sizes]
    finally:
        fmu.close()
    np.testing.assert_allclose(zs, library_chain_states(12, sizes, h=2e-3, drag=(0.3, 0.0, -1.0), method=method,
                                                        tolerance=tolerance), rtol=1e-13)


# -- the work limit (deterministic: counted, not timed) ------------------------------------------
def test_a_step_needing_more_work_than_max_work_is_refused_with_the_numbers(mass_spring_unzipped):
    """chain:10 with h = 1e-3 s over one step of 1e4 s: 1e7 substeps (measured here about a minute
    compiled, two hours on the numpy path); refused before any substep, naming the counts."""
    fmu = Driven(mass_spring_unzipped, start_values={"scene": "chain:10", "h": 1e-3, "fx": 1.0})
    try:
        before = fmu.get("x")
        assert not fmu.step(1e4)
        message = fmu.refusals[-1]
        assert all(text in message for text in ["10000000 substeps", "60 unknowns", "`max_work` = 1e+07"]), message
        assert fmu.get("x") == before
    finally:
        fmu.close()


def test_raising_max_work_lets_the_refused_step_run(mass_spring_unzipped):
    """1000 compiled substeps of chain:10 are 1000 x (60 + 30) / 50 = 1800 work units."""
    fmu = Driven(mass_spring_unzipped, start_values={"scene": "chain:10", "h": 1e-3, "max_work": 1799.0})
    try:
        assert not fmu.step(1.0)
        fmu.set("max_work", 1800.0)
        assert fmu.step(1.0), fmu.refusals
    finally:
        fmu.close()


# -- the memory limit (estimated before anything is built) -----------------------------------
@pytest.mark.parametrize("scene", ["chain:1000000", "cloth:1000"])
def test_a_scene_over_the_memory_limit_is_refused_before_it_is_built(mass_spring_unzipped, scene):
    """Both were allowed before: chain:1000000 reached 4.2 GB, cloth:1000 5.5 GB and a MemoryError."""
    fmu = Driven(mass_spring_unzipped, start_values={"scene": scene})
    try:
        refusal = next(text for text in fmu.refusals if "initialization refused" in text)
        assert all(part in refusal for part in [f"`scene` = '{scene}'", "MiB, more than the limit of 2048 MiB",
                                                "`max_memory`"]), refusal
    finally:
        fmu.close()


def test_a_scene_file_over_the_memory_limit_is_refused_naming_it(mass_spring_unzipped, tmp_path):
    n = 1000
    scene = {"particles": {"position": [[0.0, 0.0, -0.1 * i] for i in range(n)], "mass": 1.0, "pinned": [0]},
             "springs": {"pairs": [[i, i + 1] for i in range(n - 1)], "stiffness": 100.0}, "handle": n - 1}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    fmu = Driven(mass_spring_unzipped, start_values={"scene": str(path), "max_memory": 100.0})
    try:
        refusal = next(text for text in fmu.refusals if "initialization refused" in text)
        assert str(path) in refusal and "more than the limit of 100 MiB" in refusal
    finally:
        fmu.close()


def test_a_scene_larger_than_the_process_can_have_is_refused_whatever_max_memory_says(mass_spring_unzipped):
    """Issue 26: `max_memory` = 1e308 MB (inf in bytes) let chain:5000000 run into a MemoryError at 6.9 GB."""
    script = textwrap.dedent(f"""
        import resource, sys
        resource.setrlimit(resource.RLIMIT_AS, (6900 * 2**20, resource.RLIM_INFINITY))
        sys.path.insert(0, {str(ROOT)!r})
        from tests.fmu_driver import Driven
        fmu = Driven({str(mass_spring_unzipped)!r}, start_values={{"scene": "chain:5000000", "max_memory": 1e308}})
        print(next(text for text in fmu.refusals if "initialization refused" in text))
        fmu.close()
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "more than this process can have (6900 MiB" in done.stdout, done.stdout


def test_running_out_of_memory_is_said_so_not_as_an_internal_error():
    from fmu_src.slave_support import describe

    message = describe(MemoryError())
    assert "out of memory" in message and "internal error" not in message


def test_the_largest_chain_under_the_default_limit_is_built_and_one_more_is_not():
    from integrator.model import builders as scenes

    assert scenes.estimated_memory(scenes.MAX_CHAIN, scenes.MAX_CHAIN - 1) <= scenes.DEFAULT_MAX_MEMORY_BYTES
    with pytest.raises(scenes.SceneError, match="more than the limit"):
        scenes.load_scene(f"chain:{scenes.MAX_CHAIN + 1}")


# -- never silently wrong (issue 22): the guard through a host ----------------------------------
def hanging_chain_file(tmp_path):
    from integrator.model.builders import hanging_chain

    setup = hanging_chain(20, stiffness=1e6, damping=1.0)
    scene = setup.scene
    data = {"particles": {"position": setup.positions.tolist(), "velocity": setup.velocities.tolist(),
                          "mass": scene.mass.tolist(), "pinned": np.flatnonzero(scene.pinned).tolist()},
            "springs": {"pairs": scene.springs.pairs.tolist(), "stiffness": scene.springs.stiffness.tolist(),
                        "rest_length": scene.springs.rest_length.tolist(), "damping": scene.springs.damping.tolist()},
            "gravity": scene.gravity.tolist(), "handle": int(scene.handle)}
    path = tmp_path / "hanging_chain.json"
    path.write_text(json.dumps(data))
    return str(path)


def hanging_chain_handle(seconds: float):
    """The hanging chain's handle after ``seconds`` dragged by (1, 0, 0) N, from the library at a tight tolerance."""
    from integrator.model.builders import hanging_chain

    setup = hanging_chain(20, stiffness=1e6, damping=1.0)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    result = lib.advance(system.bind((1.0, 0.0, 0.0)), state, lib.Rodas4(), seconds, 0.05, tolerance=1e-9)
    return setup.positions[-1], result.state.x[-3:]


@pytest.mark.parametrize("method", ["sdirk2", "rosenbrock"])
def test_a_stiff_chain_at_a_large_step_stays_physical_and_the_redone_steps_are_warned_of(mass_spring_unzipped,
                                                                                          tmp_path, method):
    """Linearized steps of 0.05 s once threw this chain kilometres with OK; the guard redoes them in halves."""
    fmu = Driven(mass_spring_unzipped, start_values={"scene": hanging_chain_file(tmp_path), "method": method,
                                                     "h": 0.05, "fx": 1.0})
    try:
        for _ in range(4):
            assert fmu.step(0.05), fmu.refusals
            assert fmu.get("max_strain") < 1e-3  # the hanging chain's own strain is about 1e-4
        start, reference = hanging_chain_handle(0.2)
        handle = np.array([fmu.get("x"), fmu.get("y"), fmu.get("z")])
        assert np.linalg.norm(handle - reference) <= np.linalg.norm(reference - start)  # within the swing
        assert fmu.warnings and all(method in text and "redone in halves" in text for text in fmu.warnings)
    finally:
        fmu.close()


def test_a_step_nothing_redid_is_not_warned_of(mass_spring_unzipped, tmp_path):
    fmu = Driven(mass_spring_unzipped, start_values={"scene": hanging_chain_file(tmp_path), "method": "sdirk2",
                                                     "h": 1e-3, "fx": 1.0})
    try:
        assert fmu.step(0.05) and fmu.warnings == []
    finally:
        fmu.close()

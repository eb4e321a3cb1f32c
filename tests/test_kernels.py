"""The compiled kernels against the numpy path: every method with a kernel, fixed and adaptive, on chains,
cloth, a scene file, pinned particles, damping, penalty lines and the definite Jacobian.

The numpy path (``compiled=False``) is the readable reference; a fixed-step kernel must give the same
state to 1e-12 of the state's size. Where round-off is amplified it can only agree to what the
amplification leaves: adaptive stepping divides by an error estimate that is itself a difference of
nearly equal states (a relative 1e-16 becomes about 1e-9 of the next step size), and a high-order
extrapolation weights its rows by coefficients in the hundreds; there the kernel must take the same
accepted and rejected steps and orders and agree to 1e-9.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import integrator as lib
from integrator.compiled import KERNEL_DIGEST, PACKAGE_NAME, kernels
from integrator.model.builders import chain, cloth, load_scene, max_strain, with_spring_stiffness
from integrator.stepping.compiled import scene_arrays
from integrator.stepping.plan import Kernel

KERNEL_METHODS = [name for name, cls in lib.METHODS.items() if cls.compiled]
ADAPTIVE_KERNEL_METHODS = [name for name in KERNEL_METHODS if name in lib.ADAPTIVE_METHODS]
#: agreement asked of a kernel, relative to the largest position or velocity
AGREEMENT = 1e-12
#: ... where round-off is amplified (see the module docstring)
AMPLIFIED_AGREEMENT = 1e-9


def damped_scene_with_penalty_lines():
    """Springs with damping along them, linear damping, two slanted penalty lines, one pinned particle, 2-D."""
    positions = np.array([[0.0, 0.0], [0.11, -0.02], [0.2, 0.01], [0.32, 0.0]])
    scene = lib.Scene(
        mass=np.array([1.0, 0.3, 0.4, 0.5]), pinned=np.array([True, False, False, False]), dim=2,
        springs=lib.Springs.create([[0, 1], [1, 2], [2, 3], [1, 3]], [800.0, 600.0, 700.0, 50.0], 0.1, [0.5, 0.3, 0.0, 0.1]),
        penalty_lines=lib.PenaltyLines.create([2, 3], [[0.0, 0.0], [0.3, -0.1]], [[1.0, 0.2], [0.3, 1.0]], [200.0, 80.0]),
        gravity=np.array([0.0, -9.81]), linear_damping=0.05, handle=3)
    system = lib.MassSpringSystem(scene)
    return system, system.initial_state(positions, np.full((4, 2), 0.1))


def scene_file(tmp_path_factory):
    data = {"particles": {"position": [[0, 0, 0], [0.1, 0, -0.05], [0.2, 0.02, -0.1], [0.3, 0.0, -0.12]],
                          "velocity": [[0, 0, 0], [0.2, 0, 0], [0, 0.3, 0], [0, 0, 0]],
                          "mass": [1, 0.2, 0.3, 0.25], "pinned": [0]},
            "springs": {"pairs": [[0, 1], [1, 2], [2, 3], [0, 2]], "stiffness": 2000.0, "rest_length": None,
                        "damping": 0.4},
            "gravity": [0, 0, -9.81], "handle": 3}
    path = tmp_path_factory.mktemp("scene") / "scene.json"
    path.write_text(json.dumps(data))
    return load_scene(str(path))


def from_setup(setup, **options):
    system = lib.MassSpringSystem(setup.scene, **options)
    return system, system.initial_state(setup.positions, setup.velocities)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return {
        "cloth:4 (dense)": from_setup(cloth(4)),
        "chain:30 (block tridiagonal)": from_setup(chain(30)),
        "cloth:5 (banded)": from_setup(cloth(5)),
        "cloth:5 damped, definite Jacobian": from_setup(with_spring_stiffness(cloth(5), 0.0, damping=0.2),
                                                        definite_jacobian=True),
        "scene file": from_setup(scene_file(tmp_path_factory)),
        "2-D, damping and penalty lines": damped_scene_with_penalty_lines(),
    }


SCENES = ["cloth:4 (dense)", "chain:30 (block tridiagonal)", "cloth:5 (banded)", "cloth:5 damped, definite Jacobian",
          "scene file", "2-D, damping and penalty lines"]


def drag_for(system):
    return np.linspace(0.3, -0.2, system.scene.dim)


def assert_same_state(compiled, reference, agreement=AGREEMENT):
    scale = max(np.max(np.abs(reference.x)), np.max(np.abs(reference.v)), 1.0)
    np.testing.assert_allclose(compiled.x, reference.x, rtol=0, atol=agreement * scale)
    np.testing.assert_allclose(compiled.v, reference.v, rtol=0, atol=agreement * scale)


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("method", KERNEL_METHODS)
def test_a_fixed_step_kernel_equals_the_numpy_path(scenes, scene, method):
    system, state = scenes[scene]
    dynamics = system.bind(drag_for(system))
    compiled = lib.advance(dynamics, state, lib.make_method(method), 0.01, 2e-3, stepwise=True)
    reference = lib.advance(dynamics, state, lib.make_method(method), 0.01, 2e-3, stepwise=True, compiled=False)
    assert compiled.path.startswith("compiled_") and not reference.path.startswith("compiled_")
    assert (compiled.substeps, compiled.rejected_steps) == (reference.substeps, reference.rejected_steps)
    assert_same_state(compiled.state, reference.state)


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("method", ADAPTIVE_KERNEL_METHODS)
def test_an_adaptive_kernel_takes_the_numpy_paths_steps(scenes, scene, method):
    system, state = scenes[scene]
    dynamics = system.bind(drag_for(system))
    compiled = lib.advance(dynamics, state, lib.make_method(method), 0.02, 0.01, tolerance=1e-6)
    reference = lib.advance(dynamics, state, lib.make_method(method), 0.02, 0.01, tolerance=1e-6, compiled=False)
    assert (compiled.substeps, compiled.rejected_steps) == (reference.substeps, reference.rejected_steps)
    assert compiled.proposal.order == reference.proposal.order
    # the next step is 0.9 err^(-1/k) h, and err a tolerance-sized difference of extrapolated states
    # whose round-off (1e-13 of them) is 1e-6 of it: the proposals agree to what is left of that
    assert compiled.proposal.step == pytest.approx(reference.proposal.step, rel=1e-4)
    assert_same_state(compiled.state, reference.state, AMPLIFIED_AGREEMENT)


@pytest.mark.parametrize("method", ADAPTIVE_KERNEL_METHODS)
def test_an_adaptive_kernel_continues_from_the_numpy_paths_proposal(scenes, method):
    # the proposal is the same object on both paths: a run may switch between them
    system, state = scenes["chain:30 (block tridiagonal)"]
    dynamics = system.bind(drag_for(system))
    first = lib.advance(dynamics, state, lib.make_method(method), 0.01, 0.01, tolerance=1e-7, compiled=False)
    compiled = lib.advance(dynamics, first.state, lib.make_method(method), 0.01, 0.01, tolerance=1e-7,
                           proposal=first.proposal)
    reference = lib.advance(dynamics, first.state, lib.make_method(method), 0.01, 0.01, tolerance=1e-7,
                            proposal=first.proposal, compiled=False)
    assert (compiled.substeps, compiled.proposal.order) == (reference.substeps, reference.proposal.order)
    assert_same_state(compiled.state, reference.state, AMPLIFIED_AGREEMENT)


def test_the_extrapolation_kernel_splits_a_diverging_macro_step_as_the_numpy_path():
    setup = load_scene("chain:200")
    system, state = from_setup(setup)
    dynamics = system.bind(np.array([1.0, 0.0, 0.0]))
    compiled = lib.advance(dynamics, state, lib.ExtrapolatedEuler(6), 0.025, 0.025)
    reference = lib.advance(dynamics, state, lib.ExtrapolatedEuler(6), 0.025, 0.025, compiled=False)
    assert compiled.rejected_steps == reference.rejected_steps > 0
    assert_same_state(compiled.state, reference.state, AMPLIFIED_AGREEMENT)


def test_a_kernel_reports_an_explicit_blow_up_as_the_numpy_path():
    system, state = from_setup(chain(12))
    dynamics = system.bind(np.zeros(3))
    # (near overflow the two orders of summation part: the substep may differ, the message not)
    for compiled in (None, False):
        with pytest.raises(lib.StepFailure, match=r"substep \d+ of 1000: explicit_euler produced a non-finite state"):
            lib.advance(dynamics, state, lib.ExplicitEuler(), 10.0, 0.01, compiled=compiled)  # h w = 2.2: grows 5.8x per step


def test_pinned_particles_stay_put_in_the_kernel():
    system, state = from_setup(cloth(5))
    result = lib.advance(system.bind(np.array([0.0, 0.0, 1.0])), state, lib.Rodas4(), 0.05, 0.01)
    pinned = np.repeat(system.scene.pinned, 3)
    np.testing.assert_array_equal(result.state.x[pinned], state.x[pinned])
    np.testing.assert_array_equal(result.state.v[pinned], 0.0)


#: A process that steps a small chain compiled (explicit Euler: the kernels that compile fastest)
#: and prints the kernels' cache folder and what numba's cache said about that kernel.
CACHED_RUN = """
import numpy as np
import integrator as lib
from integrator.compiled import cache_folder, kernels
from integrator.model.builders import chain

setup = chain(3)
system = lib.MassSpringSystem(setup.scene)
lib.advance(system.bind(np.zeros(3)), system.initial_state(setup.positions), lib.ExplicitEuler(), 0.01, 1e-3,
            compiled=True)
stats = kernels().explicit_fixed.stats
print(cache_folder())
print(len(stats.cache_hits), len(stats.cache_misses))
"""


def run_with_cache_folder(folder):
    """``(cache folder, cache hits, cache misses)`` of :data:`CACHED_RUN` in a new process."""
    checkout = str(Path(lib.__file__).parents[1])  # (this checkout's integrator, not an installed one)
    environment = {**os.environ, "STIFFSPRING_CACHE_DIR": str(folder),
                   "PYTHONPATH": os.pathsep.join([checkout, os.environ.get("PYTHONPATH", "")])}
    completed = subprocess.run([sys.executable, "-c", CACHED_RUN], capture_output=True, text=True, env=environment,
                               timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    where, counts = completed.stdout.split("\n")[:2]
    hits, misses = map(int, counts.split())
    return Path(where), hits, misses


@pytest.fixture(scope="module")
def first_cached_run(tmp_path_factory):
    """A process that compiled the kernels it used into an empty cache folder."""
    return run_with_cache_folder(tmp_path_factory.mktemp("kernel-cache"))


def test_kernels_are_cached_in_a_folder_keyed_by_their_source(first_cached_run):
    folder, hits, misses = first_cached_run
    assert (hits, misses) == (0, 1)  # an empty cache: compiled
    assert KERNEL_DIGEST in folder.name
    package = folder / PACKAGE_NAME
    assert {path.name for path in package.glob("*.py")} == {
        path.name for path in (Path(lib.__file__).parent / "kernels").glob("*.py")}
    assert any((package / "__pycache__").glob("explicit.explicit_fixed-*.nbi"))  # numba's index: the code is on disk


def test_a_second_process_loads_the_compiled_kernels_from_the_cache(first_cached_run):
    folder, _, _ = first_cached_run
    assert run_with_cache_folder(folder.parent) == (folder, 1, 0)


def test_chains_factorize_by_blocks_and_cloth_by_the_band(scenes):
    paths = {name: lib.plan(system.bind(drag_for(system)), state, lib.Rodas4(), step=1e-3, substeps=1).kernel.value
             for name, (system, state) in scenes.items()}
    assert paths["chain:30 (block tridiagonal)"] == "compiled_block_tridiagonal"
    assert paths["cloth:5 (banded)"] == "compiled_banded"
    assert paths["cloth:4 (dense)"] == "compiled_dense"


@pytest.mark.parametrize("particles", [3, 12])
def test_a_short_chain_factorizes_by_blocks_too(particles):
    """Small enough for a dense LU, but from two free particles O(n) blocks beat O(n^3) entries (issue 22)."""
    system, state = from_setup(chain(particles))
    chosen = lib.plan(system.bind(drag_for(system)), state, lib.Rodas4(), step=1e-3, substeps=1)
    assert chosen.kernel.value == "compiled_block_tridiagonal"


def block_storage(blocks):
    """The kernels' block-tridiagonal storage of ``blocks[(i, j)]`` (3x3 each) and its layout, 2 block rows."""
    n, dim, lower = 6, 3, 5
    block_size = 3 * n * dim
    layout = kernels().MatrixLayout(kind=kernels().BLOCK_TRIDIAGONAL, n_free=n, lower=lower, upper=lower,
                                    size=2 * block_size + (3 * lower + 1) * n, values=block_size, dim=dim)
    storage = np.zeros(layout.size)
    dense = np.zeros((n, n))
    for (i, j), block in blocks.items():
        start = (i * 3 + (j - i + 1)) * 9
        storage[start:start + 9] = np.ravel(block)
        dense[3 * i:3 * i + 3, 3 * j:3 * j + 3] = block
    return storage, layout, dense


@pytest.mark.parametrize("first_block", [np.diag([0.0, 1.0, 1.0]), np.diag([4.0, 3.0, 5.0])])
def test_block_lu_falls_back_to_pivoted_band_lu_on_a_singular_pivot_block(first_block):
    # [[D0, I], [I, 2 I]] is regular even when D0 is singular: the block LU cannot
    # start there, the band LU with row interchanges can
    storage, layout, dense = block_storage({(0, 0): first_block, (0, 1): np.eye(3), (1, 0): np.eye(3),
                                            (1, 1): 2.0 * np.eye(3)})
    pivots = np.zeros(layout.n_free + 2, dtype=np.int64)
    scene, _ = scene_arrays(*from_setup(chain(3))[:1], Kernel.DENSE)  # (not read by this layout)
    assert kernels().factor(storage, layout, pivots, scene) == kernels().OK
    b = np.arange(1.0, 7.0)
    expected = np.linalg.solve(dense, b)
    kernels().substitute(storage, layout, pivots, scene, b, 0.0)
    assert pivots[-1] == (1 if first_block[0, 0] == 0 else 0)
    np.testing.assert_allclose(b, expected, rtol=1e-13, atol=1e-13)


@pytest.fixture(scope="module")
def cg_cloth():
    """cloth:20: 1 194 unknowns, a wide band: the planner's CG path, with the definite spring Jacobian."""
    system, state = from_setup(cloth(20))
    assert lib.plan(system.bind(), state, lib.LinearizedImplicitEuler(), step=1 / 60, substeps=1).definite_jacobian
    return system, state


def test_the_cg_kernel_takes_the_numpy_cg_paths_steps(cg_cloth, monkeypatch):
    # (every solve to rtol, as the numpy path's: the stopping rule that follows the step's error is the kernel's)
    monkeypatch.setattr("integrator.linalg.factorizations.CG_LOCAL_ERROR_FRACTION", 0.0)
    system, state = cg_cloth
    dynamics = system.bind(np.array([0.0, 0.0, 0.5]))
    compiled = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), 1 / 30, 1 / 60, solver=lib.AutoSolver(rtol=1e-12))
    reference = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), 1 / 30, 1 / 60,
                            solver=lib.AutoSolver(rtol=1e-12), compiled=False)
    assert (compiled.path, reference.path) == ("compiled_cg", "cg")
    # the same Jacobi-CG from zero, to the same residual: the iterations agree to a few
    assert abs(compiled.linear_iterations - reference.linear_iterations) <= 2
    assert_same_state(compiled.state, reference.state, AMPLIFIED_AGREEMENT)


def test_the_cg_kernel_refuses_a_matrix_without_a_positive_diagonal(cg_cloth):
    system, _ = cg_cloth
    scene, layout = scene_arrays(system, Kernel.CG, lib.AutoSolver(), definite=True)
    storage = np.zeros(layout.size)
    pivots = np.zeros(layout.n_free + 2, dtype=np.int64)
    assert kernels().factor(storage, layout, pivots, scene) == kernels().CG_FAILED  # the caller falls back to numpy


@pytest.mark.parametrize("compiled", [None, False])
def test_rosenbrock_fixed_steps_split_where_the_linearization_fails(cg_cloth, compiled):
    # RODAS4 at h = 1/60 on the falling cloth: unguarded, one step reached velocities of 1e3-1e13 m/s;
    # its free estimate exceeds the state's scale, the step is redone in halves and stays physical
    system, state = cg_cloth
    dynamics = system.bind(np.array([0.0, 0.0, 0.5]))
    result = lib.advance(dynamics, state, lib.Rodas4(), 0.1, 1 / 60, solver=lib.AutoSolver(rtol=1e-10),
                         compiled=compiled)
    assert result.rejected_steps > 0
    assert np.max(np.abs(result.state.v)) < 10.0  # free fall for 0.1 s reaches 1 m/s


def test_the_guard_is_the_same_in_the_kernel_and_in_numpy(cg_cloth):
    system, state = cg_cloth
    dynamics = system.bind(np.array([0.0, 0.0, 0.5]))
    compiled = lib.advance(dynamics, state, lib.Rodas4(), 1 / 30, 1 / 60, solver=lib.AutoSolver(rtol=1e-12))
    reference = lib.advance(dynamics, state, lib.Rodas4(), 1 / 30, 1 / 60, solver=lib.AutoSolver(rtol=1e-12),
                            compiled=False)
    assert compiled.rejected_steps == reference.rejected_steps > 0
    assert_same_state(compiled.state, reference.state, AMPLIFIED_AGREEMENT)


def test_only_a_first_same_as_last_tableau_reuses_its_last_stage():
    from integrator.methods.dopri5 import DOPRI5_TABLEAU
    from integrator.methods.runge_kutta import ButcherTableau

    classical_rk4 = ButcherTableau(a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
                                   b_hat=(0.0, 0.0, 0.0, 1.0))
    dopri5_a, dopri5_b, _ = DOPRI5_TABLEAU.arrays
    rk4_a, rk4_b, _ = classical_rk4.arrays
    assert kernels().first_same_as_last(dopri5_a, dopri5_b)
    assert not kernels().first_same_as_last(rk4_a, rk4_b)


def interval_arguments(system, state, method):
    """A compiled interval's arguments to its driver, as :mod:`integrator.stepping.compiled` makes them."""
    dynamics = system.bind(drag_for(system))
    chosen = lib.plan(dynamics, state, method, step=1e-3, substeps=3)
    scene, layout = scene_arrays(system, chosen.kernel, chosen.linear.policy, definite=chosen.definite_jacobian)
    return state.flat(), 3, 1e-3, 10, dynamics.drag.astype(float), scene, layout


def counting_misses(monkeypatch, driver):
    """A list that grows by one each time ``driver`` goes through numba's dispatcher."""
    misses = []
    remember = driver._remember
    monkeypatch.setattr(driver, "_remember", lambda *args: (misses.append(args[0]), remember(*args)))
    driver._entries.clear()
    return misses


def test_a_repeated_interval_reuses_the_entry_point_and_gets_the_dispatchers_state(scenes, monkeypatch):
    system, state = scenes["cloth:4 (dense)"]
    method = lib.Rodas4()
    driver = kernels().halving_interval
    y, *rest = interval_arguments(system, state, method)
    coefficients = method.compiled_coefficients(kernels())
    through_dispatcher = y.copy()
    expected = driver.dispatcher(through_dispatcher, *rest, rosenbrock=coefficients)
    misses = counting_misses(monkeypatch, driver)
    outcomes = []
    for _ in range(3):
        repeated = y.copy()
        outcomes.append((driver(repeated, *rest, rosenbrock=coefficients), repeated))
    assert len(misses) == 1
    for outcome, repeated in outcomes:
        assert outcome == expected
        np.testing.assert_array_equal(repeated, through_dispatcher)


def test_a_new_scene_or_method_gets_its_own_entry_point(scenes, monkeypatch):
    driver = kernels().halving_interval
    misses = counting_misses(monkeypatch, driver)
    for name in ("cloth:4 (dense)", "chain:30 (block tridiagonal)"):
        system, state = scenes[name]
        for method in (lib.Rodas4(), lib.LinearizedImplicitEuler()):
            y, *rest = interval_arguments(system, state, method)
            driver(y, *rest, rosenbrock=method.compiled_coefficients(kernels()))
    assert len(misses) == 4


def test_arrays_of_different_layouts_get_different_entry_points():
    """numba compiles C-contiguous, Fortran, strided and float32 arrays apart: none may get another's entry point."""
    driver = kernels().explicit_fixed
    forces = np.arange(12.0).reshape(3, 4)
    variants = (forces, np.asfortranarray(forces), forces[:, ::2], forces.astype(np.float32))
    assert len({driver._key((variant, 1, 1e-3), {}) for variant in variants}) == 4


@pytest.mark.parametrize("method", ADAPTIVE_KERNEL_METHODS)
def test_repeated_adaptive_intervals_reuse_their_entry_point(scenes, monkeypatch, method):
    """Each adaptive interval builds its own control tuple: it is known by its numbers' types, not its identity."""
    system, state = scenes["cloth:4 (dense)"]
    dynamics = system.bind(drag_for(system))
    stepper = lib.make_method(method)
    misses = counting_misses(monkeypatch, kernels().adaptive_interval)
    for _ in range(3):
        state = lib.advance(dynamics, state, stepper, 0.01, 0.01, tolerance=1e-6).state
    assert len(misses) == 1


def test_the_kernels_interval_growth_is_the_systems(scenes):
    """An explicit interval's blow-up check (integrator.stepping.guard) decides alike on both paths."""
    from integrator.stepping.compiled import compiled_interval_growth

    system, state = scenes["cloth:4 (dense)"]
    dynamics = system.bind(drag_for(system))
    method = lib.SymplecticEuler()
    chosen = lib.plan(dynamics, state, method, step=1e-3, substeps=20)
    after = lib.advance(dynamics, state, method, 0.02, 1e-3).state
    gain, held = dynamics.interval_growth(state, after, 0.02)
    compiled_gain, compiled_held = compiled_interval_growth(chosen, system, dynamics.drag, state, after, 0.02)
    assert held > 0 and abs(compiled_held - held) <= 1e-12 * held
    assert abs(compiled_gain - gain) <= 1e-10 * held


@pytest.mark.parametrize("scene", SCENES)
def test_the_kernels_observables_are_the_systems(scenes, scene):
    """What MassSpring publishes after a compiled step: the system's energies and max_strain, to round-off."""
    from integrator.stepping.compiled import compiled_observables

    system, state = scenes[scene]
    dynamics = system.bind(drag_for(system))
    result = lib.advance(dynamics, state, lib.Rodas4(), 0.02, 1e-3)
    assert result.plan.kernel is not None
    kinetic, potential = system.energy(result.state)
    expected = max_strain(system.scene, result.state.x.reshape(-1, system.scene.dim))
    scale = abs(kinetic) + abs(potential) + 1.0
    compiled = compiled_observables(result.plan, system, result.state)
    assert compiled[0] == pytest.approx(kinetic, rel=0, abs=1e-12 * scale)
    assert compiled[1] == pytest.approx(potential, rel=0, abs=1e-12 * scale)
    assert compiled[2] == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_a_non_finite_length_is_an_infinite_strain_in_the_kernels_too(scenes):
    from integrator.stepping.compiled import compiled_observables

    system, state = scenes["chain:30 (block tridiagonal)"]
    result = lib.advance(system.bind(drag_for(system)), state, lib.Rodas4(), 0.01, 1e-3)
    x = result.state.x.copy()
    x[-1] = np.inf
    broken = type(result.state)(x, result.state.v)
    assert max_strain(system.scene, x.reshape(-1, 3)) == math.inf
    assert compiled_observables(result.plan, system, broken)[2] == math.inf


def test_a_flat_view_is_the_flat_state_and_a_copy_where_it_must_be():
    y = np.arange(12.0)
    viewed = lib.SecondOrderState.from_flat(y)
    assert viewed.flat_view() is y
    separate = lib.SecondOrderState(np.arange(6.0), np.arange(6.0, 12.0))
    np.testing.assert_array_equal(separate.flat_view(), y)
    shifted = lib.SecondOrderState.from_flat(y[2:])  # (views of a vector that is not [x, v] itself)
    np.testing.assert_array_equal(shifted.flat_view(), y[2:])
    twice = lib.SecondOrderState(y[:6], y[:6])  # (both halves the same view of a 2n vector)
    np.testing.assert_array_equal(twice.flat_view(), np.concatenate([y[:6], y[:6]]))


def test_a_prepared_call_with_arguments_of_another_type_goes_through_the_dispatcher():
    setup = chain(12)
    system = lib.MassSpringSystem(setup.scene)
    scene, _ = scene_arrays(system, Kernel.BLOCK_TRIDIAGONAL)
    y = system.initial_state(setup.positions).flat()
    prepared = kernels().observables.prepared(scene=scene)
    expected = kernels().observables.dispatcher(y, scene)
    assert prepared(y) == expected
    assert prepared(y) == expected  # (the entry point found by the first call)
    read_only = y.copy()
    read_only.flags.writeable = False  # (numba types it apart from a writable array)
    assert prepared(read_only) == expected
    assert prepared(y + 0.01) == kernels().observables.dispatcher(y + 0.01, scene)


def cloth_handle(h, *, stiffness=1e4, seconds=0.2, fraction=None, monkeypatch=None, compiled=None):
    """cloth:20's handle after ``seconds`` of fixed implicit Euler steps of ``h`` (compiled CG, or numpy's with
    ``compiled=False``), and the CG iterations; ``fraction``: CG_LOCAL_ERROR_FRACTION for the run."""
    if fraction is not None:
        monkeypatch.setattr("integrator.linalg.factorizations.CG_LOCAL_ERROR_FRACTION", fraction)
    system, state = from_setup(with_spring_stiffness(cloth(20), stiffness))
    dynamics, method, iterations = system.bind(np.array([0.0, 0.0, 0.5])), lib.LinearizedImplicitEuler(), 0
    for _ in range(round(seconds / 0.01)):
        result = lib.advance(dynamics, state, method, 0.01, h, compiled=compiled)
        assert result.path == ("cg" if compiled is False else "compiled_cg")
        state, iterations = result.state, iterations + result.linear_iterations
    handle = system.scene.handle
    return state.x[3 * handle:3 * handle + 3], iterations


@pytest.mark.parametrize("compiled", [None, False], ids=["compiled", "numpy"])
def test_a_solve_only_as_exact_as_the_step_stays_within_the_methods_own_error(monkeypatch, compiled):
    """Issue 24: CG stops when its error is a tenth of implicit Euler's own; the handle is then within a
    hundredth of the method's error (h = 1 ms against h = 0.25 ms) of a solve to rtol 1e-10."""
    loose, _ = cloth_handle(1e-3, fraction=0.1, monkeypatch=monkeypatch, compiled=compiled)
    tight, _ = cloth_handle(1e-3, fraction=0.0, monkeypatch=monkeypatch, compiled=compiled)
    finer, _ = cloth_handle(2.5e-4, fraction=0.0, monkeypatch=monkeypatch, compiled=compiled)
    method_error = np.abs(tight - finer).max()
    assert method_error > 1e-4
    assert np.abs(loose - tight).max() < 0.01 * method_error


@pytest.mark.parametrize("compiled", [None, False], ids=["compiled", "numpy"])
def test_a_solve_only_as_exact_as_the_step_takes_fewer_iterations(monkeypatch, compiled):
    _, loose = cloth_handle(1e-3, fraction=0.1, monkeypatch=monkeypatch, compiled=compiled)
    _, tight = cloth_handle(1e-3, fraction=0.0, monkeypatch=monkeypatch, compiled=compiled)
    assert loose < 0.75 * tight


def test_the_compiled_and_the_numpy_rule_agree_within_the_tolerance_they_allow(monkeypatch):
    compiled, _ = cloth_handle(1e-3, fraction=0.1, monkeypatch=monkeypatch)
    numpy_path, _ = cloth_handle(1e-3, fraction=0.1, monkeypatch=monkeypatch, compiled=False)
    tight, _ = cloth_handle(1e-3, fraction=0.0, monkeypatch=monkeypatch)
    assert np.abs(compiled - numpy_path).max() < 2 * (np.abs(compiled - tight).max() + np.abs(numpy_path - tight).max())


def carried_cloth(compiled, *, carry: bool, intervals: int = 6, h: float = 0.01):
    """cloth:20 after ``intervals`` communication steps of one implicit Euler substep each, CG's memory carried
    from each to the next (``carry``) or not, and the CG iterations."""
    system, state = from_setup(with_spring_stiffness(cloth(20), 1e4))
    dynamics, method, memory, iterations = system.bind(np.array([0.0, 0.0, 0.5])), lib.LinearizedImplicitEuler(), None, 0
    for _ in range(intervals):
        result = lib.advance(dynamics, state, method, h, h, compiled=compiled, solve_memory=memory)
        state, iterations = result.state, iterations + result.linear_iterations
        memory = result.solve_memory if carry else None
    return state, iterations


@pytest.mark.parametrize("compiled", [None, False], ids=["compiled", "numpy"])
def test_intervals_carrying_cgs_memory_reach_the_state_of_one_interval_bit_for_bit(compiled):
    """Issue 24: CG's memory (its last solutions) passed from interval to interval continues the solves as
    within one interval: six communication steps of one substep are one interval of six substeps."""
    carried, carried_iterations = carried_cloth(compiled, carry=True)
    system, state = from_setup(with_spring_stiffness(cloth(20), 1e4))
    whole = lib.advance(system.bind(np.array([0.0, 0.0, 0.5])), state, lib.LinearizedImplicitEuler(), 0.06, 0.01,
                        compiled=compiled)
    np.testing.assert_array_equal(carried.x, whole.state.x)
    np.testing.assert_array_equal(carried.v, whole.state.v)
    assert carried_iterations == whole.linear_iterations


@pytest.mark.parametrize("compiled", [None, False], ids=["compiled", "numpy"])
def test_carrying_cgs_memory_saves_iterations_where_each_interval_takes_one_substep(compiled):
    # (0.69 measured over these 20 steps of the falling cloth: a warm start and, from the third, the step's tolerance)
    _, carried = carried_cloth(compiled, carry=True, intervals=20)
    _, cold = carried_cloth(compiled, carry=False, intervals=20)
    assert carried < 0.8 * cold


def after_halves(compiled, monkeypatch, fraction, h=1 / 60):
    """The falling cloth:20 after three communication steps of one implicit Euler substep ``h`` each (CG's memory
    carried), the first redone in halves (not corrected: the halves are the case), the handle, and the CG
    iterations of the two steps after the halves."""
    monkeypatch.setattr("integrator.linalg.factorizations.CG_LOCAL_ERROR_FRACTION", fraction)
    monkeypatch.setattr(lib.LinearizedImplicitEuler, "corrects_refused_steps", False)
    setup = cloth(20)
    system = lib.MassSpringSystem(setup.scene)
    dynamics, state, memory, iterations = system.bind(np.array([0.0, 0.0, 0.5])), system.initial_state(setup.positions), None, 0
    for step in range(3):
        result = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), 1 / 60, h, compiled=compiled,
                             solve_memory=memory)
        assert step or h < 1 / 60 or result.rejected_steps > 0  # (the memory the next steps meet: the halves')
        state, memory = result.state, result.solve_memory
        iterations += result.linear_iterations if step else 0
    handle = setup.scene.handle
    return state.x[3 * handle:3 * handle + 3], iterations


@pytest.mark.parametrize("compiled", [None, False], ids=["compiled", "numpy"])
def test_after_a_step_redone_in_halves_the_solves_are_only_as_exact_as_the_step(monkeypatch, compiled):
    """Issue 24: the step after halves meets solutions of another tau; their accelerations measure its error."""
    loose, loose_iterations = after_halves(compiled, monkeypatch, 0.1)
    tight, tight_iterations = after_halves(compiled, monkeypatch, 0.0)
    finer, _ = after_halves(compiled, monkeypatch, 0.0, h=1 / 240)
    assert loose_iterations < 0.8 * tight_iterations
    assert np.abs(loose - tight).max() < 0.01 * np.abs(tight - finer).max()


def test_a_solve_memory_of_another_scene_is_refused_naming_it():
    system, state = from_setup(with_spring_stiffness(cloth(20), 1e4))
    foreign = lib.linalg.SolveMemory((1e-4,), (np.zeros(5),))
    with pytest.raises(ValueError, match="`solve_memory` must hold one or two solutions of the scene's"):
        lib.advance(system.bind(np.zeros(3)), state, lib.LinearizedImplicitEuler(), 0.01, 0.01, solve_memory=foreign)

"""Built-in scenes, the JSON scene format and its errors, and the solve paths large scenes take."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import integrator as lib
from integrator.model.builders import SceneError, chain, cloth, load_scene, max_strain, scene_from_dict, with_spring_stiffness
from integrator.methods.core import LinearCache


@pytest.mark.parametrize("width", [2, 3, 7])
def test_cloth_has_structural_shear_and_bend_springs(width):
    springs = cloth(width).scene.springs
    expected = 2 * width * (width - 1) + 2 * (width - 1) ** 2 + 2 * width * max(width - 2, 0)
    assert springs.pairs.shape == (expected, 2)
    assert len({tuple(sorted(p)) for p in springs.pairs.tolist()}) == expected  # no duplicates


@pytest.mark.parametrize("setup", [chain(5), cloth(4)], ids=["chain", "cloth"])
def test_built_in_scenes_start_with_relaxed_springs(setup):
    system = lib.MassSpringSystem(setup.scene)
    x = setup.positions.ravel()
    springs_only = [t for t in system.force_terms(x, np.zeros_like(x)) if t.dfdx is not None and t.dfdv is None]
    assert max_strain(setup.scene, setup.positions) < 1e-15  # rest lengths are the initial distances
    np.testing.assert_allclose(springs_only[0].force, 0.0, atol=1e-12)


def test_cloth_pins_two_corners_and_drags_a_free_one():
    setup = cloth(5)
    assert setup.scene.pinned.sum() == 2 and not setup.scene.pinned[setup.scene.handle]


def test_the_built_in_particle_on_line_is_the_planar_particle_with_z_pulled_back_as_y():
    k = lib.model.builders.DEFAULT_STIFFNESS
    planar = lib.MassSpringSystem(lib.particle_on_line_scene(k=k))
    spatial = lib.MassSpringSystem(load_scene("particle_on_line").scene)
    assert (planar.scene.dim, spatial.scene.dim) == (2, 3) and planar.scene.handle == spatial.scene.handle == 0
    in_plane = planar.forces(np.array([0.3, -0.2]), np.array([0.5, 0.1]), np.array([1.0, 2.0]))
    in_space = spatial.forces(np.array([0.3, -0.2, -0.2]), np.array([0.5, 0.1, 0.1]), np.array([1.0, 2.0, 2.0]))
    np.testing.assert_array_equal(in_space, [in_plane[0], in_plane[1], in_plane[1]])


@pytest.mark.parametrize("spec", ["chain:1", "chain:x", "cloth:0", "cloth:-3", "no_such_scene", ""])
def test_bad_scene_spec_is_refused_by_name(spec):
    with pytest.raises(SceneError, match="scene|chain|cloth"):
        load_scene(spec)


@pytest.mark.parametrize("spec", ["chain:" + "9" * 5000, "cloth:" + "1" * 13, "x" * 256, "a\0b", "d/" * 3000])
def test_a_scene_string_no_file_system_or_integer_can_take_is_refused_as_a_scene(spec):
    """Issue 26: these were 'internal error' (int()'s digit limit, a file name too long, a NUL byte)."""
    with pytest.raises(SceneError, match="scene") as error:
        load_scene(spec)
    assert len(str(error.value)) < 400  # (the value is shortened, not pasted whole)


GOOD = {
    "particles": {"position": [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "mass": 0.5, "pinned": [0]},
    "springs": {"pairs": [[0, 1], [1, 2]], "stiffness": [100, 200], "rest_length": None, "damping": 0.1},
    "gravity": [0, 0, -9.81],
    "handle": 2,
}


def test_json_scene_loads_with_defaults_and_scalars(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(GOOD))
    setup = load_scene(str(path))
    np.testing.assert_array_equal(setup.scene.mass, [0.5, 0.5, 0.5])
    np.testing.assert_array_equal(setup.scene.springs.rest_length, [1.0, 1.0])  # null: initial distances
    np.testing.assert_array_equal(setup.velocities, 0.0)
    assert setup.scene.pinned.tolist() == [True, False, False] and setup.scene.handle == 2


def broken(path, value):
    data = json.loads(json.dumps(GOOD))
    *parents, key = path
    target = data
    for parent in parents:
        target = target[parent]
    if value is KeyError:
        del target[key]
    else:
        target[key] = value
    return data


@pytest.mark.parametrize("path, value, message", [
    (("particles",), KeyError, "`scene.particles` is missing"),
    (("particles", "position"), [[0, 0], [1, 0]], "`particles.position`"),
    (("particles", "mass"), [1, 2], "`particles.mass` must have shape [3]"),
    (("particles", "mass"), 0.0, "`particles.mass` must be positive"),
    (("particles", "pinned"), [7], "`particles.pinned` must index particles 0..2"),
    (("springs", "pairs"), [[0, 3]], "`springs.pairs` must index particles 0..2"),
    (("springs", "pairs"), [[1, 1]], "two different particles"),
    (("springs", "stiffness"), [-1, 1], "`springs.stiffness` must be non-negative"),
    (("springs", "stiffness"), ["a", 1], "`springs.stiffness` must contain numbers"),
    (("springs", "damping"), float("nan"), "`springs.damping` must be finite"),
    (("gravity",), [0, 0], "`gravity` must have shape [3]"),
    (("handle",), 5, "`handle` must be a particle index 0..2"),
    (("extra",), 1, "unknown scene field(s) `extra`"),
    # found by the fuzz of issue 15: each was an "internal error" or silently accepted
    (("springs", "pairs"), [[0, 1], [1, 2, 0]], "`springs.pairs` must be a list of [i, j] pairs"),
    (("particles", "mass"), [1, 10**400, 1], "`particles.mass` has a number too large for a float"),
    (("particles", "position"), [[0, 0, 0], [1, 0, 0], [-1e300, 0, 0]], "initial distances overflow"),
    (("springs", "dampng"), 0.1, "`springs.dampng`"),
    (("particles", "masss"), 1.0, "`particles.masss`"),
    (("particles", "mass"), "1", "`particles.mass` must have shape [3]"),
    (("particles", "mass"), ["1", 1, 1], "`particles.mass` must contain numbers"),
    (("particles", "mass"), [True, 1, 1], "`particles.mass` must contain numbers"),
    (("springs", "pairs"), [[0, True]], "`springs.pairs` must be a list of [i, j] pairs"),
    (("particles", "pinned"), [0, 2], "`handle` = 2 is pinned"),
])
def test_malformed_scene_names_the_field(path, value, message):
    with pytest.raises(SceneError) as error:
        scene_from_dict(broken(path, value))
    assert message in str(error.value)


@pytest.mark.parametrize("build, message", [
    (lambda: chain(3, stiffness=-1.0), "`springs.stiffness` must be non-negative, got -1.0"),
    (lambda: lib.Springs(np.array([[0, 1]]), 1.0, np.nan), "`springs.rest_length` must be finite, got nan"),
    (lambda: lib.Springs.create([[1, 1]], 1.0, 1.0), "`springs.pairs` must join two different particles"),
    (lambda: lib.Springs.create([[0, True]], 1.0, 1.0), "`springs.pairs` must be a list of [i, j] pairs"),
    (lambda: cloth(3, total_mass=0.0), "`particles.mass` must be positive for free particles, got 0.0"),
    (lambda: lib.Scene(mass=1.0, pinned=np.zeros(2, dtype=bool), dim=3, springs=lib.Springs.create([[0, 2]], 1.0, 1.0)),
     "`springs.pairs` must index particles 0..1, got 0..2"),
    (lambda: lib.Scene(mass=1.0, pinned=np.array([True, False]), dim=3, handle=0), "`handle` = 0 is pinned"),
    (lambda: lib.Scene(mass=1.0, pinned=np.zeros(1, dtype=bool), dim=3, handle=True),
     "`handle` must be a particle index 0..0"),
    (lambda: lib.Scene(mass=1.0, pinned=np.zeros(1, dtype=bool), dim=3, gravity=[0.0, 0.0]),
     "`gravity` must have shape [3]"),
    (lambda: lib.particle_on_line_scene(k=np.nan), "`penalty_lines.stiffness` must be finite, got nan"),
    (lambda: lib.particle_on_line_scene(k=1.0, c=-0.1), "`linear_damping` must be non-negative, got -0.1"),
    (lambda: lib.PenaltyLines.create([0], [[0.0, 0.0]], [[0.0, 0.0]], 1.0),
     "`penalty_lines.directions` must be non-zero"),
    (lambda: lib.MassSpringSystem(chain(2).scene).initial_state([[0, 0, 0], [0, 0, np.inf]]),
     "`positions` must be finite, got inf"),
])
def test_a_scene_made_in_code_is_refused_by_the_rules_and_words_a_scene_file_gets(build, message):
    # one checked constructor for built-in scenes, scene files and callers' own (integrator.model.scene)
    with pytest.raises(SceneError) as error:
        build()
    assert message in str(error.value)


def test_scene_values_are_stored_as_checked_arrays_of_their_shapes():
    springs = lib.Springs.create([[0, 1], [1, 2]], 100, [1, 2])
    assert springs.pairs.dtype == np.int64 and springs.pairs.shape == (2, 2)
    np.testing.assert_array_equal(springs.stiffness, [100.0, 100.0])
    np.testing.assert_array_equal(springs.damping, [0.0, 0.0])
    lines = lib.PenaltyLines.create([0], [[0.0, 0.0]], [[3.0, 4.0]], 5.0)
    np.testing.assert_allclose(lines.directions, [[0.6, 0.8]], rtol=1e-15)  # stored as a unit vector
    scene = lib.Scene(mass=2.0, pinned=[False, True, False], dim=2, springs=springs, gravity=(0, -9.81), handle=2)
    np.testing.assert_array_equal(scene.mass, [2.0, 2.0, 2.0])
    assert scene.gravity.dtype == float and scene.pinned.tolist() == [False, True, False]


def test_unreadable_scene_file_is_refused(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(SceneError, match="not readable JSON"):
        load_scene(str(path))


def test_stiffness_override_keeps_topology_and_rest_lengths():
    setup = chain(4)
    changed = with_spring_stiffness(setup, 5e3, damping=0.2)
    np.testing.assert_array_equal(changed.scene.springs.stiffness, 5e3)
    np.testing.assert_array_equal(changed.scene.springs.damping, 0.2)
    np.testing.assert_array_equal(changed.scene.springs.rest_length, setup.scene.springs.rest_length)
    assert with_spring_stiffness(setup, 0.0) is setup


# -- assembly and solve paths -----------------------------------------------
def coo_jacobian(system, x, v, which):
    """The Jacobian assembled the straightforward way: COO triplets to CSR, every call."""
    parts = [getattr(t, which) for t in system.force_terms(x, v) if getattr(t, which) is not None]
    rows = np.concatenate([p.rows for p in parts])
    cols = np.concatenate([p.cols for p in parts])
    values = np.concatenate([p.values for p in parts])
    return sp.csr_matrix((values, (rows, cols)), shape=(system.ndof, system.ndof))


def test_pattern_assembly_equals_coo_assembly_on_a_moving_damped_cloth():
    setup = with_spring_stiffness(cloth(6), 0.0, damping=0.3)
    system = lib.MassSpringSystem(setup.scene)
    rng = np.random.default_rng(7)
    x = setup.positions.ravel() + 0.01 * rng.normal(size=system.ndof)
    v = rng.normal(size=system.ndof)
    evaluation = system.evaluate(x, v)
    for which in ("dfdx", "dfdv"):
        reference = coo_jacobian(system, x, v, which)
        assert abs(getattr(evaluation, which) - reference).max() <= 1e-14 * abs(reference).max()


def zero_rest_length_chain(n=40):
    setup = chain(n, stiffness=500.0, rest_length=0.0, linear_damping=0.05)
    return lib.MassSpringSystem(setup.scene), setup


def test_linear_scene_factorizes_once_and_matches_a_fresh_sparse_solve():
    system, setup = zero_rest_length_chain()
    assert system.linear
    state = system.initial_state(setup.positions)
    dynamics, h = system.bind((1.0, 0.0, 0.5)), 1e-2
    # the numpy path (the kernels factorize every step: cheaper there than a cache)
    result = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), 5 * h, h, compiled=False)
    assert result.path == "factorized_once" and len(system.derived(LinearCache).factorizations) == 1
    # the same five steps solved from scratch with scipy
    x, v = state.x, state.v
    free = system.free_dofs
    for _ in range(5):
        e = system.evaluate(x, v, dynamics.drag)
        A = (sp.diags(system.mass_per_dof) - h * e.dfdv - h * h * e.dfdx).tocsr()[free][:, free]
        dv = np.zeros_like(v)
        dv[free] = spla.spsolve(A.tocsc(), (h * (e.f + h * (e.dfdx @ v)))[free])
        v = v + dv
        x = x + h * v
    np.testing.assert_allclose(result.state.x, x, rtol=1e-12, atol=1e-14)


def test_nonlinear_scene_is_not_treated_as_linear():
    system = lib.MassSpringSystem(chain(40).scene)
    assert not system.linear
    state = system.initial_state(chain(40).positions)
    result = lib.advance(system.bind((0.0, 0.0, 0.0)), state, lib.LinearizedImplicitEuler(), 1e-2, 1e-2)
    in_python = lib.advance(system.bind((0.0, 0.0, 0.0)), state, lib.LinearizedImplicitEuler(), 1e-2, 1e-2,
                            compiled=False)
    assert (result.path, in_python.path) == ("compiled_block_tridiagonal", "banded")


def test_auto_solver_uses_cg_on_large_cloth_and_matches_the_direct_path(monkeypatch):
    # CG takes the definite spring Jacobian; a direct solve of the system with that Jacobian agrees
    # (every solve to rtol: the rule that stops CG at the step's own error, which applies once pieces of a step
    # redone in halves are remembered, is tested in test_kernels.py)
    monkeypatch.setattr("integrator.linalg.factorizations.CG_LOCAL_ERROR_FRACTION", 0.0)
    setup = cloth(20)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    dynamics, h = system.bind((0.0, 0.0, 1.0)), 1 / 60
    definite = lib.MassSpringSystem(setup.scene, definite_jacobian=True).bind((0.0, 0.0, 1.0))
    auto, direct, method = lib.AutoSolver(rtol=1e-12), lib.DirectSolver(), lib.LinearizedImplicitEuler()
    a = d = state
    for _ in range(3):
        result = lib.advance(dynamics, a, method, h, h, solver=auto)
        assert result.path == "compiled_cg" and result.linear_iterations > 0 and result.plan.definite_jacobian
        a = result.state
        d = lib.advance(definite, d, method, h, h, solver=direct).state
    # CG to rtol 1e-12 on a matrix of condition ~1e4: positions agree to 1e-9 m
    np.testing.assert_allclose(a.x, d.x, rtol=0, atol=1e-9)


def test_auto_solver_falls_back_to_lu_when_cg_fails():
    n = 1500
    # symmetric but indefinite, and too wide a band for banded LU: the auto policy tries CG,
    # which is not applicable, and the direct fallback solves it
    A = sp.diags([0.5 * np.ones(n - 200), np.ones(n - 1), np.where(np.arange(n) % 2, 3.0, -3.0), np.ones(n - 1),
                  0.5 * np.ones(n - 200)], [-200, -1, 0, 1, 200], format="csr")
    x_true = np.linspace(-1, 1, n)
    result = lib.AutoSolver().solve(A, A @ x_true)
    assert result.converged and result.method == "cg" and result.fell_back
    np.testing.assert_allclose(result.x, x_true, rtol=1e-10, atol=1e-12)


def test_auto_solver_solves_small_systems_directly():
    A = sp.identity(10, format="csr") * 2.0
    assert lib.AutoSolver().solve(A, np.ones(10)).method == "dense"


def test_amg_preconditioned_cg_matches_the_direct_solve_on_a_large_cloth(monkeypatch):
    monkeypatch.setattr("integrator.linalg.factorizations.CG_LOCAL_ERROR_FRACTION", 0.0)  # (as the test above)
    setup = cloth(60)  # 10 794 unknowns: above the planner's AMG_MIN_SIZE
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=True)
    dynamics, h = system.bind((0.0, 0.0, 1.0)), 1 / 60
    state = system.initial_state(setup.positions)
    state = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), h, h).state
    auto = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), h, h, solver=lib.AutoSolver(rtol=1e-12))
    direct = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), h, h, solver=lib.DirectSolver())
    # (from the flat cloth, a step of 1/60 s is not physical, 1.5 kJ of stretch from 1 J moved: the guard
    # redoes it in halves, the same under both solves; multigrid needs under 100 iterations a solve)
    assert auto.path == "cg_amg" and auto.rejected_steps == direct.rejected_steps
    assert auto.linear_iterations < 100 * (1 + auto.rejected_steps)
    np.testing.assert_allclose(auto.state.x, direct.state.x, rtol=0, atol=1e-9)


def test_exactly_zero_right_hand_side_takes_the_at_rest_path():
    system = lib.MassSpringSystem(chain(4).scene)
    state = lib.SecondOrderState(np.zeros(12), np.zeros(12))  # all particles at one point: no spring force
    gravity_free = lib.MassSpringSystem(lib.Scene(mass=system.scene.mass, pinned=system.scene.pinned, dim=3,
                                                  springs=system.scene.springs, handle=3))
    result = lib.advance(gravity_free.bind((0.0, 0.0, 0.0)), state, lib.LinearizedImplicitEuler(), 0.01, 0.01)
    assert result.path == "at_rest"
    np.testing.assert_array_equal(result.state.x, state.x)


@pytest.mark.parametrize("definite", [False, True])
def test_compiled_assembly_equals_the_numpy_kernels_on_a_moving_damped_cloth(definite):
    setup = with_spring_stiffness(cloth(32), 0.0, damping=0.3)  # 5 766 springs: the compiled path
    system = lib.MassSpringSystem(setup.scene)
    assert system.compiled_assembly_possible
    rng = np.random.default_rng(11)
    x = setup.positions.ravel() + 0.01 * rng.normal(size=system.ndof)
    v = rng.normal(size=system.ndof)
    fast = system.evaluate(x, v, np.array([0.1, 0.2, 0.3]), definite=definite, compiled_assembly=True)
    slow = system.evaluate(x, v, np.array([0.1, 0.2, 0.3]), definite=definite)
    np.testing.assert_allclose(fast.f, slow.f, rtol=1e-12, atol=1e-12)
    for which in ("dfdx_values", "dfdv_values"):
        reference = getattr(slow, which)
        np.testing.assert_allclose(getattr(fast, which), reference, rtol=0, atol=1e-12 * np.abs(reference).max())


def test_a_pinned_particle_given_a_velocity_in_the_scene_file_stays_put():
    data = json.loads(json.dumps(GOOD))
    data["particles"]["velocity"] = [[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    setup = scene_from_dict(data)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    final = lib.advance(system.bind((0.0, 0.0, 0.0)), state, lib.LinearizedImplicitEuler(), 0.1, 0.01).state
    np.testing.assert_array_equal(final.x[:3], setup.positions[0])


def test_compiled_free_system_matrix_equals_the_numpy_one():
    setup = with_spring_stiffness(cloth(32), 0.0, damping=0.2)
    system = lib.MassSpringSystem(setup.scene)
    x = setup.positions.ravel() + 0.01
    v = np.full(system.ndof, 0.1)
    evaluation = system.evaluate(x, v, compiled_assembly=True)
    fast = system.free_system_matrix(evaluation, 1 / 60, compiled_assembly=True)
    slow = system.pattern.free_matrix(system.system_values(evaluation, 1 / 60))
    assert abs(fast - slow).max() <= 1e-14 * abs(slow).max()


def test_a_misspelt_nested_field_is_refused_with_the_valid_names():
    with pytest.raises(SceneError) as error:
        scene_from_dict(broken(("springs", "dampng"), 0.1))
    assert "valid in `springs`: pairs, stiffness, rest_length, damping" in str(error.value)


def test_a_deeply_nested_scene_file_is_refused(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(SceneError, match="too deeply"):
        load_scene(str(path))


def test_a_scene_file_over_the_size_limit_is_refused_before_reading(tmp_path, monkeypatch):
    import integrator.model.builders as scenes

    path = tmp_path / "big.json"
    path.write_text(json.dumps(GOOD))
    monkeypatch.setattr(scenes, "MAX_SCENE_FILE_BYTES", path.stat().st_size - 1)
    monkeypatch.setattr(type(path), "read_text", lambda *a, **k: pytest.fail("the file was read"))
    with pytest.raises(SceneError, match="bytes, more than"):
        load_scene(str(path))


def test_json_constants_are_not_numbers(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(GOOD).replace('"damping": 0.1', '"damping": NaN'))
    with pytest.raises(SceneError, match="NaN is not a number"):
        load_scene(str(path))


@pytest.mark.parametrize("spec", ["chain:\u00b2", "cloth:\u0663"])
def test_a_non_ascii_digit_in_a_scene_count_is_refused_by_name(spec):
    with pytest.raises(SceneError, match="must be a positive integer"):
        load_scene(spec)


def mutated_scenes():
    """Hypothesis: GOOD with one field replaced by arbitrary JSON."""
    from hypothesis import strategies as st

    json_values = st.recursive(
        st.none() | st.booleans() | st.integers(-10**30, 10**30) | st.floats(allow_nan=True) | st.text(max_size=5),
        lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
        max_leaves=12)
    paths = st.sampled_from([("particles",), ("particles", "position"), ("particles", "velocity"),
                             ("particles", "mass"), ("particles", "pinned"), ("springs",), ("springs", "pairs"),
                             ("springs", "stiffness"), ("springs", "rest_length"), ("springs", "damping"),
                             ("gravity",), ("handle",), ("extra",), ("springs", "extra")])
    return st.tuples(paths, json_values)


def test_fuzzed_scenes_load_or_are_refused_by_name_never_otherwise():
    """A scene dict with any one field replaced: a SceneSetup or a SceneError, no other exception."""
    from hypothesis import given, settings

    @settings(max_examples=300, deadline=None, derandomize=True)
    @given(mutated_scenes())
    def check(case):
        path, value = case
        try:
            scene_from_dict(broken(path, value))
        except SceneError:
            pass

    check()


def test_a_scene_file_naming_a_key_twice_is_refused_with_the_key(tmp_path):
    """Issue 26: json keeps the last of two equal keys silently, so a typo could pass as a scene."""
    path = tmp_path / "twice.json"
    path.write_text('{"particles": {"position": [[0, 0, 0], [0.1, 0, 0]], "mass": 1, "mass": 2, "pinned": [0]},'
                    ' "springs": {"pairs": [[0, 1]], "stiffness": 10}}')
    with pytest.raises(SceneError, match="'mass' appears twice"):
        load_scene(str(path))


def test_the_smallest_scene_over_the_memory_limit_reads_above_the_limit():
    """Issue 26: chain:485889 was 'about 2048 MB, more than the limit of 2048 MB'."""
    from integrator.model.builders import MAX_CHAIN

    with pytest.raises(SceneError) as error:
        load_scene(f"chain:{MAX_CHAIN + 1}")
    need = float(str(error.value).split("need about ")[1].split(" MiB")[0])
    assert need > 2048 and "more than the limit of 2048 MiB" in str(error.value)


def four_particle_chain(stiffness: list[float]):
    positions = [[0.0, 0.0, -0.1 * i] for i in range(4)]
    return scene_from_dict({"particles": {"position": positions, "mass": 1.0, "pinned": [0]},
                            "springs": {"pairs": [[0, 1], [1, 2], [2, 3]], "stiffness": stiffness, "rest_length": None},
                            "gravity": [0, 0, -9.81], "handle": 3})


def test_a_stiffness_spread_beyond_double_precision_is_refused_naming_the_springs():
    """Issue 26: springs [1, 1e100, 1] N/m threw the handle to z = +980 m in 0.2 s, with OK."""
    with pytest.raises(SceneError, match=r"spring 1 has 1e\+100 N/m and spring 0 1 N/m, a ratio of 1e\+100"):
        four_particle_chain([1.0, 1e100, 1.0])


def test_the_largest_stiffness_spread_allowed_steps_as_a_rigid_link():
    import integrator as lib

    def handle_after(stiffness):
        setup = four_particle_chain(stiffness)
        system = lib.MassSpringSystem(setup.scene)
        state = lib.advance(system.bind(), system.initial_state(setup.positions), lib.LinearizedImplicitEuler(),
                            0.2, 1e-3).state
        return state.x[-3:]

    np.testing.assert_allclose(handle_after([1.0, 1e20, 1.0]), handle_after([1.0, 1e10, 1.0]), atol=1e-5)


@pytest.mark.parametrize("method", ["implicit_euler", "implicit_euler_newton"])  # (compiled, and numpy's dense)
def test_a_scene_stiff_beyond_double_precision_everywhere_is_refused_saying_so(method):
    """Issue 26: springs of 1e21 N/m all along are refused at any step; the refusal said "reduce `h`",
    which cannot help: the springs' round-off (k l eps) is far more than the weights (9.81 N)."""
    import integrator as lib

    setup = four_particle_chain([1e21, 1e21, 1e21])
    system = lib.MassSpringSystem(setup.scene)
    with pytest.raises(lib.StepFailure) as refused:
        lib.advance(system.bind([0.0, 0.0, 0.0]), system.initial_state(setup.positions), lib.make_method(method),
                    0.01, 1e-3)
    message = str(refused.value)
    assert "the springs' round-off is larger than the forces that move the scene" in message
    assert "against loads of 9.81 N" in message and "reduce `h`" not in message


def test_a_scene_refused_for_its_step_is_still_told_to_reduce_it():
    import integrator as lib

    setup = four_particle_chain([1e3, 1e3, 1e3])
    system = lib.MassSpringSystem(setup.scene)
    assert system.roundoff_note(system.initial_state(setup.positions)) is None

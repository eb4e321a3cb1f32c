"""Every force kernel's Jacobians against central finite differences, and force invariants."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from integrator import MassSpringSystem, PenaltyLines, Scene, Springs
from integrator.model import forces as F
from tests.helpers import finite_difference_jacobian

RNG_SEED = 20011


def dense(triplets, ndof):
    if triplets is None:
        return np.zeros((ndof, ndof))
    return sp.coo_matrix((triplets.values, (triplets.rows, triplets.cols)), shape=(ndof, ndof)).toarray()


def random_springs(rng, n, s, dim):
    pairs = np.array([rng.choice(n, 2, replace=False) for _ in range(s)])
    x = rng.normal(size=(n, dim))
    v = rng.normal(size=(n, dim))
    stiffness = rng.uniform(1, 100, s)
    rest = rng.uniform(0.1, 2.0, s)  # mixes stretched and compressed springs
    damping = rng.uniform(0.5, 3.0, s)
    return x, v, pairs, stiffness, rest, damping


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("with_damping", [False, True])
def test_spring_dfdx_matches_finite_differences(dim, with_damping):
    rng = np.random.default_rng(RNG_SEED + dim)
    n, s = 5, 7
    x, v, pairs, k, rest, c = random_springs(rng, n, s, dim)
    c = c if with_damping else np.zeros(s)
    terms = F.spring_forces(x, v, pairs, k, rest, c)
    numeric = finite_difference_jacobian(
        lambda z: F.spring_forces(z.reshape(n, dim), v, pairs, k, rest, c).force.ravel(), x.ravel()
    )
    np.testing.assert_allclose(dense(terms.dfdx, n * dim), numeric, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_spring_dfdv_matches_finite_differences(dim):
    rng = np.random.default_rng(RNG_SEED + 10 + dim)
    n, s = 4, 6
    x, v, pairs, k, rest, c = random_springs(rng, n, s, dim)
    terms = F.spring_forces(x, v, pairs, k, rest, c)
    numeric = finite_difference_jacobian(
        lambda z: F.spring_forces(x, z.reshape(n, dim), pairs, k, rest, c).force.ravel(), v.ravel()
    )
    np.testing.assert_allclose(dense(terms.dfdv, n * dim), numeric, rtol=1e-6, atol=1e-8)


def test_undamped_spring_has_no_velocity_jacobian():
    x = np.array([[0.0, 0.0], [1.5, 0.0]])
    terms = F.spring_forces(x, np.zeros_like(x), np.array([[0, 1]]), np.array([10.0]), np.array([1.0]), np.zeros(1))
    assert terms.dfdv is None


def test_spring_forces_conserve_momentum():
    rng = np.random.default_rng(RNG_SEED + 20)
    x, v, pairs, k, rest, c = random_springs(rng, 6, 9, 3)
    force = F.spring_forces(x, v, pairs, k, rest, c).force
    np.testing.assert_allclose(force.sum(axis=0), 0.0, atol=1e-10)


def test_spring_force_is_hookes_law_along_the_spring():
    x = np.array([[0.0, 0.0], [0.0, 3.0]])
    terms = F.spring_forces(x, np.zeros_like(x), np.array([[0, 1]]), np.array([2.0]), np.array([1.0]), np.zeros(1))
    # stretched by 2 m with k = 2 N/m: 4 N pulling particle 0 towards particle 1
    np.testing.assert_allclose(terms.force, [[0.0, 4.0], [0.0, -4.0]])


def test_zero_rest_length_spring_is_linear_with_jacobian_minus_k_identity():
    x = np.array([[0.3, -0.2], [0.0, 0.0]])
    terms = F.spring_forces(x, np.zeros_like(x), np.array([[0, 1]]), np.array([5.0]), np.array([0.0]), np.zeros(1))
    np.testing.assert_allclose(terms.force[0], -5.0 * x[0])
    np.testing.assert_allclose(dense(terms.dfdx, 4)[:2, :2], -5.0 * np.eye(2))


def test_coincident_particles_with_zero_rest_length_give_finite_force():
    x = np.zeros((2, 3))
    terms = F.spring_forces(x, np.ones_like(x), np.array([[0, 1]]), np.array([5.0]), np.array([0.0]), np.ones(1))
    assert np.all(np.isfinite(terms.force)) and np.all(np.isfinite(terms.dfdx.values))


def test_penalty_line_force_is_the_slides_minus_k_y():
    x = np.array([[0.7, 0.25]])
    terms = F.penalty_line_forces(x, np.array([0]), np.zeros((1, 2)), np.array([[1.0, 0.0]]), np.array([40.0]))
    np.testing.assert_allclose(terms.force, [[0.0, -10.0]])


def test_penalty_line_jacobian_matches_finite_differences():
    rng = np.random.default_rng(RNG_SEED + 30)
    x = rng.normal(size=(3, 3))
    direction = rng.normal(size=(2, 3))
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    args = (np.array([0, 2]), rng.normal(size=(2, 3)), direction, np.array([3.0, 7.0]))
    terms = F.penalty_line_forces(x, *args)
    numeric = finite_difference_jacobian(lambda z: F.penalty_line_forces(z.reshape(3, 3), *args).force.ravel(), x.ravel())
    np.testing.assert_allclose(dense(terms.dfdx, 9), numeric, rtol=1e-7, atol=1e-7)


def test_viscous_damping_jacobian_matches_finite_differences():
    v = np.random.default_rng(RNG_SEED + 40).normal(size=(2, 2))
    terms = F.viscous_forces(v, 0.8)
    numeric = finite_difference_jacobian(lambda z: F.viscous_forces(z.reshape(2, 2), 0.8).force.ravel(), v.ravel())
    np.testing.assert_allclose(dense(terms.dfdv, 4), numeric, atol=1e-9)


def chain_scene(n=4, dim=3):
    positions = np.zeros((n, dim))
    positions[:, 0] = np.arange(n) * 1.1
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    return Scene(
        mass=np.linspace(1.0, 2.0, n),
        pinned=np.array([True] + [False] * (n - 1)),
        dim=dim,
        springs=Springs.create(pairs, 50.0, 1.0, 0.7),
        penalty_lines=PenaltyLines.create([n - 1], [np.zeros(dim)], [np.eye(dim)[0]], [20.0]),
        gravity=np.array([0.0, 0.0, -9.81])[:dim],
        linear_damping=0.3,
        handle=n - 1,
    ), positions


def random_motion(system, positions, seed):
    """A state near ``positions`` (moved by about 0.1 m, random velocities) and a dragging force."""
    rng = np.random.default_rng(seed)
    x = positions.ravel() + 0.1 * rng.normal(size=system.ndof)
    return x, rng.normal(size=system.ndof), np.array([1.0, -2.0, 0.5])


def test_assembled_system_jacobians_match_finite_differences():
    scene, positions = chain_scene()
    system = MassSpringSystem(scene)
    x, v, drag = random_motion(system, positions, RNG_SEED + 50)
    evaluation = system.evaluate(x, v, drag)
    np.testing.assert_allclose(
        evaluation.dfdx.toarray(), finite_difference_jacobian(lambda z: system.evaluate(z, v, drag).f, x), atol=1e-6
    )
    np.testing.assert_allclose(
        evaluation.dfdv.toarray(), finite_difference_jacobian(lambda z: system.evaluate(x, z, drag).f, v), atol=1e-6
    )


def test_potential_energy_gradient_is_minus_conservative_force():
    scene, positions = chain_scene()
    undamped = Scene(**{**scene.__dict__, "springs": Springs.create(scene.springs.pairs, 50.0, 1.0, 0.0),
                        "linear_damping": 0.0})
    system = MassSpringSystem(undamped)
    x = positions.ravel() + 0.05 * np.random.default_rng(RNG_SEED + 60).normal(size=system.ndof)
    v = np.zeros(system.ndof)
    from integrator import SecondOrderState

    gradient = finite_difference_jacobian(
        lambda z: np.array([system.energy(SecondOrderState(z, v))[1]]), x
    ).ravel()
    np.testing.assert_allclose(-gradient, system.evaluate(x, v).f, rtol=1e-6, atol=1e-6)


def test_definite_spring_jacobian_is_symmetric_negative_semidefinite_and_keeps_the_force():
    rng = np.random.default_rng(RNG_SEED + 70)
    x, v, pairs, k, rest, c = random_springs(rng, 6, 10, 3)  # a mix of compressed and stretched springs
    exact = F.spring_forces(x, v, pairs, k, rest, c)
    definite = F.spring_forces(x, v, pairs, k, rest, c, definite=True)
    K = dense(definite.dfdx, 18)
    np.testing.assert_array_equal(definite.force, exact.force)
    np.testing.assert_allclose(K, K.T, atol=1e-12)
    assert np.linalg.eigvalsh(K).max() <= 1e-9
    assert np.linalg.eigvalsh(dense(exact.dfdx, 18) + dense(exact.dfdx, 18).T).max() > 0  # the exact one is not


def test_definite_jacobian_equals_the_exact_one_for_stretched_undamped_springs():
    x = np.array([[0.0, 0.0, 0.0], [1.5, 0.2, 0.0], [3.0, 0.0, 0.1]])
    args = (x, np.zeros_like(x), np.array([[0, 1], [1, 2]]), np.array([10.0, 20.0]), np.array([1.0, 1.0]), np.zeros(2))
    np.testing.assert_allclose(dense(F.spring_forces(*args, definite=True).dfdx, 9), dense(F.spring_forces(*args).dfdx, 9))


def test_first_order_form_jacobian_matches_finite_differences_of_its_rhs():
    from integrator.model.builders import chain

    setup = chain(4)
    system = MassSpringSystem(setup.scene)
    dynamics = system.bind((0.3, 0.0, -1.0))
    rng = np.random.default_rng(5)
    state = system.initial_state(setup.positions + 0.01 * rng.standard_normal(setup.positions.shape),
                                 0.1 * rng.standard_normal(setup.positions.shape))
    y = state.flat()
    numeric = finite_difference_jacobian(lambda z: dynamics.first_order_rhs(0.0, z), y)
    np.testing.assert_allclose(dynamics.first_order_jacobian(0.0, y).toarray(), numeric, rtol=1e-6, atol=1e-5)
    pinned = np.concatenate([system.scene.pinned.repeat(3)] * 2)
    assert not dynamics.first_order_rhs(0.0, y)[pinned].any()  # pinned dofs stay at rest


def scene_with_a_lone_particle():
    """The chain, and a fifth particle no spring reaches: its diagonal block is only partly in the pattern."""
    scene, positions = chain_scene()
    n = positions.shape[0] + 1
    return Scene(mass=np.linspace(1.0, 2.0, n), pinned=np.array([True] + [False] * (n - 1)), dim=3,
                 springs=scene.springs, penalty_lines=scene.penalty_lines, gravity=scene.gravity,
                 linear_damping=scene.linear_damping, handle=n - 2), np.vstack([positions, [[0.0, 2.0, 0.0]]])


@pytest.mark.parametrize("compiled_assembly", [True, False], ids=["compiled", "numpy"])
def test_the_blocked_system_matrix_is_the_csr_one(compiled_assembly):
    scene, positions = scene_with_a_lone_particle()
    system = MassSpringSystem(scene)
    x, v, drag = random_motion(system, positions, RNG_SEED + 60)
    evaluation = system.evaluate(x, v, drag, compiled_assembly=compiled_assembly)
    blocked = system.free_system_matrix(evaluation, 0.01, compiled_assembly=compiled_assembly, blocked=True)
    csr = system.free_system_matrix(evaluation, 0.01, compiled_assembly=compiled_assembly)
    assert blocked.format == "bsr" and blocked.blocksize == (3, 3)
    np.testing.assert_array_equal(blocked.toarray(), csr.toarray())


def springs_alone_with_a_lone_particle():
    """:func:`scene_with_a_lone_particle` without its penalty lines and linear damping: the springs are its only
    forces with a Jacobian, so the compiled evaluation keeps their blocks."""
    scene, positions = scene_with_a_lone_particle()
    return dataclasses.replace(scene, penalty_lines=None, linear_damping=0.0), positions


def evaluations_of_springs_alone(definite: bool):
    """The spring blocks' evaluation and the scattered one at a random state, and the system."""
    scene, positions = springs_alone_with_a_lone_particle()
    system = MassSpringSystem(scene)
    x, v, drag = random_motion(system, positions, RNG_SEED + 61)
    blocks = system.evaluate(x, v, drag, definite=definite, compiled_assembly=True)
    return blocks, system.evaluate(x, v, drag, definite=definite), system


@pytest.mark.parametrize("definite", [True, False], ids=["definite", "exact"])
def test_the_spring_blocks_give_the_scattered_force_and_jacobians(definite):
    blocks, scattered, _ = evaluations_of_springs_alone(definite)
    assert blocks.springs is not None and scattered.springs is None
    np.testing.assert_allclose(blocks.f, scattered.f, rtol=1e-12, atol=1e-12)
    for ours, theirs in ((blocks.dfdx_values, scattered.dfdx_values), (blocks.dfdv_values, scattered.dfdv_values)):
        np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12 * np.abs(theirs).max())


def test_the_matrix_gathered_from_the_spring_blocks_is_the_scattered_one():
    blocks, scattered, system = evaluations_of_springs_alone(definite=False)
    gathered = system.free_system_matrix(blocks, 0.01, compiled_assembly=True, blocked=True)
    csr = system.free_system_matrix(scattered, 0.01)
    assert gathered.format == "bsr"
    np.testing.assert_allclose(gathered.toarray(), csr.toarray(), rtol=1e-12, atol=1e-12)


def test_df_dx_times_spring_by_spring_is_the_patterns_product():
    blocks, scattered, system = evaluations_of_springs_alone(definite=False)
    u = np.cos(np.arange(system.ndof))
    np.testing.assert_allclose(blocks.dfdx_times(u), scattered.dfdx @ u, rtol=1e-12, atol=1e-12)


def test_other_forces_with_a_jacobian_keep_the_scattered_values():
    scene, positions = scene_with_a_lone_particle()  # (penalty lines, linear damping)
    system = MassSpringSystem(scene)
    evaluation = system.evaluate(positions.ravel(), np.zeros(system.ndof), compiled_assembly=True)
    assert evaluation.springs is None and evaluation.dfdx_values is not None


def test_a_two_dimensional_scene_has_no_block_layout():
    scene, _ = chain_scene(dim=2)
    system = MassSpringSystem(scene)
    assert system.free_blocks() is None
    evaluation = system.evaluate(np.arange(system.ndof, dtype=float), np.zeros(system.ndof))
    assert system.free_system_matrix(evaluation, 0.01, blocked=True).format == "csr"

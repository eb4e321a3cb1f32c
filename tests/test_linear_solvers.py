"""Direct and conjugate-gradient solves: exact answers, and failures reported, not hidden."""

import numpy as np
import pytest
import scipy.sparse as sp

from integrator import ConjugateGradient, DirectSolver
from integrator.linalg.policies import DENSE_SIZE_LIMIT, LinearSolve
from tests.helpers import cloth_matrices


def laplacian_spd(n, shift=0.1):
    """1-D Laplacian plus a shift: symmetric positive definite."""
    return sp.diags([-np.ones(n - 1), (2 + shift) * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csr")


def wide_band(n, width):
    """The Laplacian plus couplings ``width`` apart: a band too wide for the banded solver."""
    return (laplacian_spd(n) + sp.diags([-0.1 * np.ones(n - width), -0.1 * np.ones(n - width)], [-width, width])).tocsr()


@pytest.mark.parametrize("n, width, method", [(5, 1, "dense"), (DENSE_SIZE_LIMIT + 50, 1, "banded"),
                                              (DENSE_SIZE_LIMIT + 150, 100, "sparse_lu")])
def test_direct_solver_recovers_the_solution(n, width, method):
    A = laplacian_spd(n) if width == 1 else wide_band(n, width)
    x_true = np.sin(np.arange(n))
    result = DirectSolver().solve(A, A @ x_true)
    assert result.converged and result.method == method
    np.testing.assert_allclose(result.x, x_true, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("n", [5, 200, 400])
def test_direct_solver_reports_a_singular_matrix(n):
    A = (laplacian_spd(n, shift=0.0) if n < 400 else wide_band(n, 100)).tolil()
    A[0, :] = 0.0
    result = DirectSolver().solve(A.tocsr(), np.ones(n))
    assert not result.converged


def test_conjugate_gradient_recovers_the_solution():
    A = laplacian_spd(300)
    x_true = np.cos(np.arange(300) / 7)
    result = ConjugateGradient(rtol=1e-12).solve(A, A @ x_true)
    assert result.converged and result.iterations > 0 and result.residual <= 1e-11
    np.testing.assert_allclose(result.x, x_true, rtol=1e-8, atol=1e-9)


def test_conjugate_gradient_reports_non_convergence_with_counts():
    A = laplacian_spd(300, shift=1e-6)
    result = ConjugateGradient(rtol=1e-12, maxiter=3).solve(A, np.ones(300))
    assert not result.converged
    assert result.iterations == 3
    assert result.residual > 1e-12
    assert "did not converge" in result.describe()


def test_conjugate_gradient_refuses_a_non_positive_diagonal():
    A = -laplacian_spd(10)
    result = ConjugateGradient().solve(A, np.ones(10))
    assert not result.converged


def test_jacobi_preconditioning_makes_a_badly_scaled_system_easy():
    # diag(1, 1e8) scaling: Jacobi makes this the identity, one iteration.
    A = sp.diags(np.logspace(0, 8, 50), format="csr")
    result = ConjugateGradient(rtol=1e-12).solve(A, np.ones(50))
    assert result.converged and result.iterations <= 2


def test_the_envelope_of_a_tridiagonal_matrix_is_one_per_row():
    from integrator.linalg.factorizations import envelope_flops

    n = 50
    tridiagonal = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csr")
    assert envelope_flops(tridiagonal) == n - 1


def test_the_envelope_of_a_dense_matrix_is_the_sum_of_squares():
    from integrator.linalg.factorizations import envelope_flops

    n = 30
    assert envelope_flops(sp.csr_matrix(np.ones((n, n)))) == sum(i * i for i in range(n))


def test_a_fallback_factorization_past_its_work_bound_is_not_tried(monkeypatch):
    """Issue 26: SuperLU on the matrix of a random graph of 20 000 particles ran for more than 5 minutes."""
    from integrator.linalg import factorizations

    n = 40
    indefinite = sp.diags([np.ones(n - 1), -0.5 * np.ones(n), np.ones(n - 1)], [-1, 0, 1], format="csr") + sp.eye(n)
    monkeypatch.setattr(factorizations, "FALLBACK_FLOP_LIMIT", 10.0)
    solve = factorizations.ConjugateGradientSolve(indefinite, rtol=1e-10, maxiter=5, multigrid=False, fallback=True)
    result = solve.solve(np.ones(n))
    assert not result.converged and not result.fell_back and "SuperLU was not tried" in result.describe()


# -- the scene's kept multigrid hierarchy -------------------------------------------------------
@pytest.mark.parametrize("width", [20, 64], ids=["one chunk", "chunked"])
def test_the_kept_multigrid_v_cycle_is_a_symmetric_positive_definite_preconditioner(width):
    """CG needs it: a smoother set again without its symmetric sweep made CG diverge (CLOTH-NOTES). At cloth:64
    the finest level is swept in chunks, Jacobi between them (:func:`~integrator.linalg.factorizations.sweep_chunks`)."""
    (_, deformed), hierarchy = cloth_matrices(width)
    cycle = hierarchy.preconditioner(deformed)
    rng = np.random.default_rng(5)
    u, w = rng.standard_normal((2, deformed.shape[0]))
    assert u @ cycle.matvec(w) == pytest.approx(w @ cycle.matvec(u), rel=1e-10)
    assert u @ cycle.matvec(u) > 0


def test_the_kept_v_cycle_is_pyamgs_v_cycle_on_the_same_levels():
    (_, deformed), hierarchy = cloth_matrices()
    ours = hierarchy.preconditioner(deformed)
    w = np.random.default_rng(6).standard_normal(deformed.shape[0])
    pyamg_cycle = hierarchy._solver.aspreconditioner(cycle="V")  # (the levels just refreshed for `deformed`)
    np.testing.assert_allclose(ours.matvec(w), pyamg_cycle.matvec(w), rtol=1e-12, atol=1e-14)


def test_a_solve_after_another_matrix_used_the_hierarchy_solves_its_own_matrix():
    from integrator.linalg.factorizations import ConjugateGradientSolve

    (rest, deformed), hierarchy = cloth_matrices()
    options = dict(rtol=1e-10, maxiter=200, multigrid=True, fallback=False, hierarchy=lambda: hierarchy)
    first, second = ConjugateGradientSolve(rest, **options), ConjugateGradientSolve(deformed, **options)
    b = np.ones(rest.shape[0])
    before = first.solve(b)
    second.solve(b)
    again = first.solve(b)
    assert before.converged and again.converged and again.iterations == before.iterations
    assert np.linalg.norm(rest @ again.x - b) <= 1e-9 * np.linalg.norm(b)


def galerkin_of_the_finest_level(hierarchy, first):
    """The finest level's kept Galerkin product, its patterns found for ``first``."""
    from integrator.linalg.factorizations import GalerkinProduct

    hierarchy.preconditioner(first)
    level = hierarchy._solver.levels[0]
    galerkin = GalerkinProduct(level.R, level.P)
    galerkin(sp.bsr_matrix(first, blocksize=(3, 3)))
    return galerkin, level


def test_the_kept_galerkin_product_of_another_matrix_of_the_same_pattern_is_scipys():
    (rest, deformed), hierarchy = cloth_matrices(40)  # (cloth:20's finest level is its coarsest)
    galerkin, level = galerkin_of_the_finest_level(hierarchy, rest)
    fine = sp.bsr_matrix(deformed, blocksize=(3, 3))
    expected = (level.R @ fine @ level.P).toarray()
    np.testing.assert_allclose(galerkin(fine).toarray(), expected, rtol=0, atol=1e-13 * np.abs(expected).max())


def test_the_kept_galerkin_product_of_a_matrix_of_another_pattern_finds_its_patterns_again():
    (rest, deformed), hierarchy = cloth_matrices(40)  # (cloth:20's finest level is its coarsest)
    galerkin, level = galerkin_of_the_finest_level(hierarchy, rest)
    # (the diagonal blocks alone: fewer blocks than the patterns kept for `rest` are for)
    entries = deformed.tocoo()
    same_particle = entries.row // 3 == entries.col // 3
    diagonal = sp.bsr_matrix(sp.coo_matrix((entries.data[same_particle], (entries.row[same_particle],
                                                                         entries.col[same_particle])),
                                           shape=deformed.shape), blocksize=(3, 3))
    expected = (level.R @ diagonal @ level.P).toarray()
    np.testing.assert_allclose(galerkin(diagonal).toarray(), expected, rtol=0, atol=1e-13 * np.abs(expected).max())


def test_a_step_solves_start_is_no_farther_from_its_solution_in_energy_than_the_extrapolation_zero_or_the_newest():
    """:meth:`StepErrorMemory.start` for the multigrid: the remembered solutions' combination nearest the solution in
    ``A``'s norm."""
    from scipy.sparse.linalg import spsolve

    from integrator.linalg.factorizations import StepErrorMemory

    (_, deformed), _ = cloth_matrices()
    rng = np.random.default_rng(8)
    b = rng.standard_normal(deformed.shape[0])
    solution = spsolve(deformed.tocsc(), b)
    memory = StepErrorMemory(scale=1.0)
    older, newest = (share * solution + 0.1 * rng.standard_normal(b.size) for share in (0.8, 0.9))
    memory.remember(1 / 60, older)
    memory.remember(1 / 60, newest)
    start, _ = memory.start(1 / 60, b, deformed, nearest=True)
    extrapolated, _ = memory.start(1 / 60, b, deformed)
    np.testing.assert_array_equal(extrapolated, 2 * newest - older)

    def energy(x):
        return (x - solution) @ (deformed @ (x - solution))

    assert energy(start) <= (1 + 1e-12) * min(energy(extrapolated), energy(np.zeros_like(b)), energy(newest))


@pytest.mark.parametrize("width", [40, 64], ids=["one chunk", "chunked"])
def test_the_compiled_v_cycle_is_the_python_one(width):
    (_, deformed), hierarchy = cloth_matrices(width)
    python_cycle = hierarchy.preconditioner(deformed)
    w = np.random.default_rng(10).standard_normal(deformed.shape[0])
    expected = python_cycle.matvec(w)
    np.testing.assert_allclose(hierarchy.compiled.v_cycle(w), expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_the_compiled_multigrid_cg_is_scipys_cg_with_the_python_v_cycle():
    import scipy.sparse.linalg as spla

    (_, deformed), hierarchy = cloth_matrices(40)
    python_cycle = hierarchy.preconditioner(deformed)
    b = np.random.default_rng(11).standard_normal(deformed.shape[0])
    counted = []
    expected, info = spla.cg(deformed, b, rtol=1e-8, maxiter=200, M=python_cycle, callback=counted.append)
    x, iterations, converged = hierarchy.compiled.solve(b, None, 1e-8 * np.linalg.norm(b), 200)
    assert info == 0 and converged and iterations == len(counted)
    np.testing.assert_allclose(x, expected, rtol=0, atol=1e-9 * np.abs(expected).max())


def test_a_hierarchy_whose_coarsest_level_is_not_definite_keeps_the_python_v_cycle():
    """The compiled CG solves the coarsest level by its Cholesky factor; where there is none, the pseudo-inverse of
    :class:`CoarseSolve` in the Python V-cycle serves."""
    from integrator.linalg.factorizations import CompiledMultigrid

    (_, deformed), hierarchy = cloth_matrices(40)
    hierarchy.preconditioner(deformed)
    levels = hierarchy._solver.levels
    assert CompiledMultigrid.of(levels) is not None
    coarsest = levels[-1].A
    levels[-1].A = -coarsest
    try:
        assert CompiledMultigrid.of(levels) is None
    finally:
        levels[-1].A = coarsest


def test_the_compiled_multigrid_cg_solves_a_zero_right_hand_side_by_zero_from_any_start():
    (_, deformed), hierarchy = cloth_matrices(40)
    hierarchy.preconditioner(deformed)
    start = np.random.default_rng(13).standard_normal(deformed.shape[0])
    x, iterations, converged = hierarchy.compiled.solve(np.zeros(deformed.shape[0]), start, 0.0, 50)
    assert converged and iterations == 0 and not np.any(x)


def test_the_multigrid_set_up_gives_the_same_bits_every_time_and_leaves_numpys_random_state_alone():
    """pyamg's spectral radius estimate starts from ``np.random.rand``: seeded for the set-up, restored after."""
    from integrator.linalg.factorizations import MultigridHierarchy

    (rest, _), _ = cloth_matrices(40)
    np.random.seed(123)
    expected_draw = np.random.rand()
    np.random.seed(123)
    first, second = MultigridHierarchy(rest), MultigridHierarchy(rest)
    assert np.random.rand() == expected_draw
    for one, other in zip(first._solver.levels[:-1], second._solver.levels[:-1]):
        np.testing.assert_array_equal(one.P.toarray(), other.P.toarray())


def cg_iterations_with(hierarchy, matrix):
    from integrator.linalg.factorizations import ConjugateGradientSolve

    solve = ConjugateGradientSolve(matrix, rtol=1e-10, maxiter=200, multigrid=True, fallback=False,
                                   hierarchy=lambda: hierarchy)
    b = np.random.default_rng(3).standard_normal(matrix.shape[0])  # (every mode, the slow ones too)
    result = solve.solve(b)
    assert result.converged and np.linalg.norm(matrix @ result.x - b) <= 1e-9 * np.linalg.norm(b)
    return result.iterations


def test_a_hierarchy_for_another_tau_preconditions_as_well_as_one_set_up_for_it():
    """A step redone in halves needs the matrices of tau / 2, tau / 4, ...: the sibling of the hierarchy of
    tau (its aggregates and prolongations) is as good a V-cycle for them as pyamg's own set-up."""
    from integrator.linalg.factorizations import MultigridHierarchy

    (_, _), hierarchy = cloth_matrices(width=40, tau=1 / 60)
    (_, deformed_at_eighth), own = cloth_matrices(width=40, tau=1 / 480)
    assert cg_iterations_with(hierarchy.sibling(), deformed_at_eighth) <= cg_iterations_with(own, deformed_at_eighth) + 1
    assert isinstance(hierarchy.sibling(), MultigridHierarchy)


def test_a_sibling_refreshed_for_its_matrix_leaves_the_original_hierarchy_as_it_was():
    (rest, deformed), hierarchy = cloth_matrices()
    w = np.random.default_rng(2).standard_normal(rest.shape[0])
    before = hierarchy.preconditioner(rest).matvec(w)
    hierarchy.sibling().preconditioner(deformed).matvec(w)
    np.testing.assert_array_equal(hierarchy.preconditioner(rest).matvec(w), before)


def test_the_scene_sets_multigrid_up_once_for_every_tau(monkeypatch):
    from integrator.linalg import factorizations
    from integrator.methods.core import LinearCache

    set_ups = []
    original = factorizations.MultigridHierarchy.__init__

    def counted(self, surrogate):
        set_ups.append(surrogate.shape)
        original(self, surrogate)

    monkeypatch.setattr(factorizations.MultigridHierarchy, "__init__", counted)
    import integrator as lib
    from integrator.model.builders import cloth

    system = lib.MassSpringSystem(cloth(20).scene, definite_jacobian=True)
    cache = system.derived(LinearCache)
    hierarchies = [cache.multigrid_hierarchy(1 / 60 / 2 ** k) for k in range(12)]  # (past the cache's 8 entries)
    assert len(set_ups) == 1 and len({id(h) for h in hierarchies}) == 12


def test_the_compiled_block_smoother_is_pyamgs_symmetric_block_gauss_seidel():
    from pyamg.relaxation.relaxation import block_gauss_seidel

    from integrator.linalg.factorizations import BlockSmoother

    (_, deformed), _ = cloth_matrices()
    A = sp.bsr_matrix(deformed, blocksize=(3, 3))
    A.sort_indices()
    rng = np.random.default_rng(4)
    b, start = rng.standard_normal((2, A.shape[0]))
    ours, theirs = start.copy(), start.copy()
    BlockSmoother(A, chunks=[0, A.shape[0] // 3])(A, ours, b)  # (one chunk: no Jacobi between chunks)
    block_gauss_seidel(A, theirs, b, iterations=1, sweep="symmetric", blocksize=3)
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12 * np.abs(theirs).max())


def test_a_diagonal_block_that_is_singular_gives_a_non_finite_smoothing_not_an_exception():
    from integrator.linalg.factorizations import BlockSmoother

    A = sp.bsr_matrix(sp.block_diag([np.eye(3), np.zeros((3, 3))]).tocsr(), blocksize=(3, 3))
    x = np.zeros(6)
    BlockSmoother(A)(A, x, np.ones(6))
    assert np.all(x[:3] == 1.0) and not np.any(np.isfinite(x[3:]))


def test_the_coarse_solve_is_exact_on_a_definite_level():
    from integrator.linalg.factorizations import CoarseSolve

    A = laplacian_spd(50)
    x = np.cos(np.arange(50.0))
    np.testing.assert_allclose(CoarseSolve()(A, A @ x), x, rtol=1e-10)


def test_the_coarse_solve_of_a_level_that_is_not_definite_is_its_pseudo_inverse():
    from integrator.linalg.factorizations import CoarseSolve

    A = laplacian_spd(50, shift=0.0).tolil()
    A[0, 0] = -1.0  # (indefinite: CG fails on such a matrix anyway, but the V-cycle must not raise)
    A = A.tocsr()
    b = np.sin(np.arange(50.0))
    np.testing.assert_allclose(CoarseSolve()(A, b), np.linalg.pinv(A.toarray()) @ b, rtol=1e-8, atol=1e-10)


def random_spring_graph(particles=20000, springs=100000, seed=1):
    rng = np.random.default_rng(seed)
    pairs = rng.integers(0, particles, (springs, 2))
    return pairs[pairs[:, 0] != pairs[:, 1]]


def particle_graph(particles, pairs):
    return sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(particles, particles)).tocsr()


def test_a_clothlike_graph_coarsens_sparsely_and_a_random_one_does_not():
    """pyamg's set-up on a random graph of 20 000 particles ran for more than 100 s (issue 26): its coarse levels are dense."""
    from integrator.linalg.factorizations import coarsening_stays_sparse
    from integrator.model.builders import cloth

    scene = cloth(100).scene
    assert coarsening_stays_sparse(particle_graph(scene.n_particles, scene.springs.pairs))
    assert not coarsening_stays_sparse(particle_graph(20000, random_spring_graph()))


def test_a_random_spring_graph_is_solved_by_jacobi_cg_where_multigrid_would_fill_in():
    import integrator as lib
    from integrator.methods.core import system_setup
    from integrator.model.scene import Scene, Springs

    particles, pairs = 20000, random_spring_graph()
    pinned = np.zeros(particles, dtype=bool)
    pinned[0] = True
    scene = Scene(mass=np.ones(particles), pinned=pinned, dim=3, springs=Springs(
        pairs=pairs, stiffness=np.full(len(pairs), 1e3), rest_length=np.full(len(pairs), 0.5)))
    assert system_setup(lib.MassSpringSystem(scene)).solve is LinearSolve.CG

"""Direct and conjugate-gradient solves: exact answers, and failures reported, not hidden."""

import numpy as np
import pytest
import scipy.sparse as sp

from integrator import ConjugateGradient, DirectSolver
from integrator.linalg.policies import DENSE_SIZE_LIMIT, LinearSolve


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
def cloth_matrices(width=20, tau=1 / 60):
    """The free-dof matrices of cloth:W at rest and after a step, and the system's kept hierarchy for ``tau``."""
    import integrator as lib
    from integrator.methods.core import LinearCache
    from integrator.model.builders import cloth

    setup = cloth(width)
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=True)
    dynamics = system.bind((0.0, 0.0, 1.0))
    state = system.initial_state(setup.positions)
    later = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), 0.05, tau / 4).state
    matrices = [system.free_system_matrix(system.evaluate(s.x, s.v, definite=True), tau) for s in (state, later)]
    return matrices, system.derived(LinearCache).multigrid_hierarchy(tau)


def test_the_kept_multigrid_v_cycle_is_a_symmetric_positive_definite_preconditioner():
    """CG needs it: a smoother set again without its symmetric sweep made CG diverge (CLOTH-NOTES)."""
    (_, deformed), hierarchy = cloth_matrices()
    cycle = hierarchy.preconditioner(deformed)
    rng = np.random.default_rng(5)
    u, w = rng.standard_normal((2, deformed.shape[0]))
    assert u @ cycle.matvec(w) == pytest.approx(w @ cycle.matvec(u), rel=1e-10)
    assert u @ cycle.matvec(u) > 0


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

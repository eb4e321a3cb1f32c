"""The multigrid's kernels on all threads: the block product and the chunked (hybrid) Gauss-Seidel sweep.

They are what a large scene's CG spends its time in (:mod:`integrator.kernels.multigrid`). The
properties: the same mathematics as the readable version, a symmetric smoother (CG needs it),
the same bits at every thread count, and two solves at once from two threads (a threaded
co-simulation master) each getting what it gets alone.
"""

import threading

import numpy as np
import pytest
import scipy.sparse as sp

from integrator.compiled import kernels, parallel_kernels
from integrator.linalg.factorizations import BlockProduct, BlockSmoother, GalerkinProduct, sweep_chunks
from tests.helpers import cloth_matrices


def block_matrix(width=8):
    """cloth:W's deformed free-dof matrix as BSR of 3x3 blocks, and its block row count."""
    (_, deformed), _ = cloth_matrices(width)
    A = sp.bsr_matrix(deformed, blocksize=(3, 3))
    A.sort_indices()
    return A, A.shape[0] // 3


def chunked_sweep(dense, x, b, chunks, forward):
    """The readable hybrid sweep: Gauss-Seidel inside each chunk, the other chunks' values from before it."""
    before, x = x.copy(), x.copy()
    for first, last in zip(chunks[:-1], chunks[1:]):
        rows = range(first, last) if forward else range(last - 1, first - 1, -1)
        for i in rows:
            block = slice(3 * i, 3 * i + 3)
            source = before.copy()
            source[3 * first:3 * last] = x[3 * first:3 * last]
            source[block] = 0.0
            x[block] = np.linalg.solve(dense[block, block], b[block] - dense[block] @ source)
    return x


def test_the_block_product_is_scipys_on_a_square_and_a_rectangular_matrix():
    A, _ = block_matrix(20)
    prolongation = sp.bsr_matrix(sp.random(A.shape[0], 60, density=0.05, random_state=3, format="csr"),
                                 blocksize=(3, 3))
    rng = np.random.default_rng(1)
    for matrix in (A, prolongation, prolongation.T.tobsr(blocksize=(3, 3))):
        x = rng.standard_normal(matrix.shape[1])
        np.testing.assert_allclose(BlockProduct(matrix) @ x, matrix @ x, rtol=1e-13, atol=1e-13 * abs(matrix @ x).max())


@pytest.mark.parametrize("forward", [True, False])
def test_a_chunked_sweep_is_gauss_seidel_inside_each_chunk_and_jacobi_between_them(forward):
    A, rows = block_matrix()
    chunks = np.array([0, rows // 3, 2 * rows // 3, rows])
    rng = np.random.default_rng(2)
    x, b = rng.standard_normal((2, A.shape[0]))
    k = kernels()
    inverse = np.empty((rows, 3, 3))
    k.inverse_diagonal_blocks(A.indptr, A.indices, A.data, inverse)
    ours = x.copy()
    k.block_gauss_seidel(A.indptr, A.indices, A.data, inverse, ours, np.empty_like(x), b, chunks, forward)
    np.testing.assert_allclose(ours, chunked_sweep(A.toarray(), x, b, chunks, forward), rtol=1e-10, atol=1e-12)


def test_the_chunked_symmetric_sweep_is_a_symmetric_operator():
    """From zero, forward then backward is ``x = S b`` with ``S`` symmetric where ``A`` is: CG's preconditioner must be."""
    A, rows = block_matrix(20)
    smoother = BlockSmoother(A, chunks=[0, 90, 200, rows])
    rng = np.random.default_rng(3)
    u, w = rng.standard_normal((2, A.shape[0]))

    def smoothed(b):
        x = np.zeros_like(b)
        smoother(A, x, b)
        return x

    assert u @ smoothed(w) == pytest.approx(w @ smoothed(u), rel=1e-12)


def test_sweep_chunks_depend_on_the_size_alone_and_cover_every_row_once():
    (_, deformed), _ = cloth_matrices(64)
    assert sweep_chunks(deformed.shape[0] // 3).size - 1 > 1  # (the chunked V-cycle test's finest level)
    for rows in (1, 1023, 1024, 5000, 99_856):
        chunks = sweep_chunks(rows)
        assert chunks[0] == 0 and chunks[-1] == rows and np.all(np.diff(chunks) > 0)
        assert np.array_equal(chunks, sweep_chunks(rows))


@pytest.mark.skipif(not parallel_kernels(), reason="numba found no thread-safe threading layer: the kernels are serial")
def test_every_thread_count_gives_the_same_bits():
    import numba

    import integrator as lib
    from integrator.model.builders import cloth

    A, rows = block_matrix(64)
    smoother = BlockSmoother(A)
    (_, deformed), hierarchy = cloth_matrices(64)
    hierarchy.preconditioner(deformed)
    level = hierarchy._solver.levels[0]
    galerkin, fine = GalerkinProduct(level.R, level.P), sp.bsr_matrix(deformed, blocksize=(3, 3))
    cloth_b = np.random.default_rng(12).standard_normal(fine.shape[0])  # (five compiled CG iterations)
    rng = np.random.default_rng(6)
    x0, b = rng.standard_normal((2, A.shape[0]))
    setup = cloth(64)
    system = lib.MassSpringSystem(setup.scene)
    x = setup.positions.ravel() + 0.01 * rng.standard_normal(system.ndof)
    evaluation = system.evaluate(x, np.zeros(system.ndof), definite=True, compiled_assembly=True)
    _, before, after = large_cloth_step()  # (the guard's sums, compiled at this size)
    assert evaluation.springs is not None  # (the matrix below gathered from the springs' blocks, by rows)
    results = []
    threads = numba.get_num_threads()
    try:
        for count in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            numba.set_num_threads(count)
            smoothed = x0.copy()
            smoother(A, smoothed, b)
            gathered = system.free_system_matrix(evaluation, 1 / 60, compiled_assembly=True, blocked=True)
            results.append((BlockProduct(A) @ b, smoothed, gathered.data, evaluation.dfdx_times(x),
                            galerkin(fine).data, hierarchy.compiled.solve(cloth_b, None, 0.0, 5)[0],
                            np.array(system.energy_balance(before, after)),
                            np.array(system.linearization_error(before, after, 1 / 60))))
    finally:
        numba.set_num_threads(threads)
    for result in results[1:]:
        assert all(np.array_equal(ours, first) for ours, first in zip(result, results[0]))


def test_the_parallel_kernels_are_threaded_where_numba_has_a_thread_safe_layer():
    import numba

    threaded = kernels().block_product.targetoptions.get("parallel", False)
    assert bool(threaded) == (numba.threading_layer() in ("tbb", "omp")) == parallel_kernels()


def test_two_threads_solving_at_once_each_get_what_they_get_alone():
    """A threaded master steps two large instances at once: the parallel kernels from two threads together
    (numba's workqueue layer would abort the process here)."""
    from integrator.linalg.factorizations import ConjugateGradientSolve

    (_, deformed), hierarchy = cloth_matrices(64)
    (_, other), other_hierarchy = cloth_matrices(64, tau=1 / 120)
    rng = np.random.default_rng(7)
    b = rng.standard_normal(deformed.shape[0])
    solves = [ConjugateGradientSolve(matrix, rtol=1e-10, maxiter=500, multigrid=True, fallback=False,
                                     hierarchy=lambda kept=kept: kept)
              for matrix, kept in ((deformed, hierarchy), (other, other_hierarchy))]
    alone = [solve.solve(b).x for solve in solves]
    together = [None, None]

    def run(index):
        for _ in range(5):
            together[index] = solves[index].solve(b).x

    workers = [threading.Thread(target=run, args=(index,)) for index in range(2)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    for mine, theirs in zip(alone, together):
        assert np.array_equal(mine, theirs)


def test_a_large_patterns_compiled_product_is_scipys():
    import integrator as lib
    from integrator.model.assembly import COMPILED_PRODUCT_MIN_NNZ
    from integrator.model.builders import cloth

    setup = cloth(64)
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=True)
    x = setup.positions.ravel()
    evaluation = system.evaluate(x + 0.01 * np.sin(np.arange(x.size)),
                                 np.zeros(system.ndof), definite=True)
    assert system.pattern.nnz >= COMPILED_PRODUCT_MIN_NNZ
    u = np.cos(np.arange(system.ndof))
    expected = evaluation.dfdx @ u
    np.testing.assert_allclose(evaluation.dfdx_times(u), expected, rtol=1e-12, atol=1e-12 * abs(expected).max())


def large_cloth_step():
    """cloth:64 (23 938 springs, past COMPILED_GUARD_MIN_SPRINGS) and a deformed state moving from its rest."""
    import integrator as lib
    from integrator.model.builders import cloth

    setup = cloth(64)
    rng = np.random.default_rng(9)
    before = lib.MassSpringSystem(setup.scene).initial_state(setup.positions)
    after = type(before)(before.x + 0.01 * rng.standard_normal(before.x.size),
                         before.v + 0.1 * rng.standard_normal(before.v.size))
    return setup, before, after


@pytest.mark.parametrize("check", ["energy_balance", "linearization_error"])
def test_the_guards_compiled_sums_over_a_large_scenes_springs_are_numpys(monkeypatch, check):
    import integrator as lib
    from integrator.model import system as system_module

    setup, before, after = large_cloth_step()
    compiled = lib.MassSpringSystem(setup.scene)
    assert compiled._compiled_guard
    monkeypatch.setattr(system_module, "COMPILED_GUARD_MIN_SPRINGS", 10**9)
    readable = lib.MassSpringSystem(setup.scene)
    assert not readable._compiled_guard
    arguments = (before, after, None) if check == "energy_balance" else (before, after, 1 / 60, None)
    np.testing.assert_allclose(getattr(compiled, check)(*arguments), getattr(readable, check)(*arguments),
                               rtol=1e-12)


def test_the_guards_compiled_linearization_test_passes_a_non_finite_state_on_as_numpy_does():
    """A NaN among the springs' misses makes the error NaN (numpy's max), which the guard refuses."""
    import integrator as lib

    setup, before, after = large_cloth_step()
    system = lib.MassSpringSystem(setup.scene)
    broken = type(after)(after.x.copy(), after.v)
    broken.x[5] = np.nan
    assert system._compiled_guard
    error, _ = system.linearization_error(before, broken, 1 / 60, None)
    assert np.isnan(error)

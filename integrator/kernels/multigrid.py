"""Block Gauss-Seidel on the 3x3 block rows of a BSR matrix: the multigrid smoother of large scenes.

pyamg's own block Gauss-Seidel is general in the block size and multiplies each block through a
generic dense product; on cloth:60 its symmetric sweep took 1.28 ms against 0.34 ms for these
loops written for 3x3 blocks (a particle's), to the same result within round-off, and the smoother
is most of a V-cycle. :class:`integrator.linalg.factorizations.BlockSmoother` puts them into pyamg's
hierarchy; the tests hold them to pyamg's.

On both cores: the product of a BSR matrix of 3x3 blocks (:func:`block_product`) runs its block
rows in parallel (a CSR matrix's, :func:`csr_product`, its rows; the Galerkin products' values,
:func:`block_matrix_product`, theirs), and the sweep (:func:`block_gauss_seidel`) its chunks of
block rows, each chunk Gauss-Seidel inside and reading the other chunks' values from before the sweep (hybrid
Gauss-Seidel). The chunks are fixed by the caller from the matrix's size alone, never from the
thread count: every thread count gives the same bits. :data:`PARALLEL` names these kernels;
:mod:`integrator.compiled` compiles them with ``parallel=True`` where numba has a thread-safe
threading layer (``prange`` below is then numba's), as plain loops elsewhere.
"""

import math

import numpy as np

#: The kernels whose ``prange`` loops run on all the process's threads (see :mod:`integrator.compiled`).
PARALLEL = ("block_product", "block_gauss_seidel", "csr_product", "block_matrix_product")

#: numba's ``prange`` in the compiled copy of the parallel kernels (:mod:`integrator.compiled` sets it); the
#: plain ``range`` here and where no thread-safe threading layer is found.
prange = range


def inverse_diagonal_blocks(indptr, indices, blocks, inverse):
    """``inverse[i]``: the inverse of block row ``i``'s diagonal block, by its adjugate (NaN where it is singular or
    missing: CG then fails on the non-finite result and says so).

    Parameters
    ----------
    indptr, indices : ndarray of int
        The BSR block pattern (sorted or not).
    blocks : ndarray, shape (nnzb, 3, 3)
    inverse : ndarray, shape (rows, 3, 3)
        Written.
    """
    for i in range(indptr.size - 1):
        diagonal = -1
        for k in range(indptr[i], indptr[i + 1]):
            if indices[k] == i:
                diagonal = k
        if diagonal < 0:
            inverse[i, :, :] = math.nan
            continue
        a = blocks[diagonal]
        c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
        c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
        c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
        determinant = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
        scale = 1.0 / determinant if determinant != 0.0 else math.nan
        inverse[i, 0, 0] = c00 * scale
        inverse[i, 1, 0] = c01 * scale
        inverse[i, 2, 0] = c02 * scale
        inverse[i, 0, 1] = (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) * scale
        inverse[i, 1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) * scale
        inverse[i, 2, 1] = (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) * scale
        inverse[i, 0, 2] = (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) * scale
        inverse[i, 1, 2] = (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) * scale
        inverse[i, 2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) * scale


def block_product(indptr, indices, blocks, x, y):
    """``y = A x`` for a BSR matrix ``A`` of 3x3 blocks (square or not), its block rows in parallel; each row's
    sum in the pattern's order whatever the thread count.

    Parameters
    ----------
    indptr, indices : ndarray of int
    blocks : ndarray, shape (nnzb, 3, 3)
    x : ndarray, shape (3 block columns,)
    y : ndarray, shape (3 block rows,)
        Written.
    """
    for i in prange(indptr.size - 1):
        r0 = r1 = r2 = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            a = blocks[k]
            x0, x1, x2 = x[3 * j], x[3 * j + 1], x[3 * j + 2]
            r0 += a[0, 0] * x0 + a[0, 1] * x1 + a[0, 2] * x2
            r1 += a[1, 0] * x0 + a[1, 1] * x1 + a[1, 2] * x2
            r2 += a[2, 0] * x0 + a[2, 1] * x1 + a[2, 2] * x2
        y[3 * i] = r0
        y[3 * i + 1] = r1
        y[3 * i + 2] = r2


def block_matrix_product(a_indptr, a_indices, a_blocks, b_indptr, b_indices, b_blocks, c_indptr, c_indices,
                         c_blocks, columns, chunks):
    """``C = A B`` for BSR matrices of 3x3 blocks, on a pattern of ``C`` known to hold ``A B``'s (a Galerkin
    product ``R (A P)`` of the multigrid, whose patterns do not change from step to step): the values only,
    the block rows in parallel in ``chunks``. Each block of ``C`` sums its products in the patterns' order
    whatever the chunks and threads.

    Parameters
    ----------
    a_indptr, a_indices, b_indptr, b_indices, c_indptr, c_indices : ndarray of int
    a_blocks, b_blocks : ndarray, shape (nnzb, 3, 3)
    c_blocks : ndarray, shape (nnzb of C, 3, 3)
        Written (blocks of ``C``'s pattern that ``A B`` does not reach are zero).
    columns : int
        ``C``'s block columns.
    chunks : ndarray of int, shape (chunk count + 1,)
        Ascending block row bounds from 0 to ``C``'s block rows.
    """
    for chunk in prange(chunks.size - 1):
        where = np.empty(columns, np.int64)  # (a row's block column -> its block in C, this chunk's own)
        for i in range(chunks[chunk], chunks[chunk + 1]):
            for q in range(c_indptr[i], c_indptr[i + 1]):
                where[c_indices[q]] = q
                c_blocks[q, :, :] = 0.0
            for p in range(a_indptr[i], a_indptr[i + 1]):
                k = a_indices[p]
                # (A's block in registers across B's row: 1.4x the speed of indexing it in the innermost loop)
                a00, a01, a02 = a_blocks[p, 0, 0], a_blocks[p, 0, 1], a_blocks[p, 0, 2]
                a10, a11, a12 = a_blocks[p, 1, 0], a_blocks[p, 1, 1], a_blocks[p, 1, 2]
                a20, a21, a22 = a_blocks[p, 2, 0], a_blocks[p, 2, 1], a_blocks[p, 2, 2]
                for r in range(b_indptr[k], b_indptr[k + 1]):
                    q = where[b_indices[r]]
                    for column in range(3):
                        b0, b1, b2 = b_blocks[r, 0, column], b_blocks[r, 1, column], b_blocks[r, 2, column]
                        c_blocks[q, 0, column] += a00 * b0 + a01 * b1 + a02 * b2
                        c_blocks[q, 1, column] += a10 * b0 + a11 * b1 + a12 * b2
                        c_blocks[q, 2, column] += a20 * b0 + a21 * b1 + a22 * b2


def csr_product(indptr, indices, values, x, y):
    """``y = A x`` for a CSR matrix ``A``, its rows in parallel, each row's sum in the pattern's order (the
    spring Jacobian's product in a linearized step's right-hand side, on the full pattern).

    Parameters
    ----------
    indptr, indices : ndarray of int
    values : ndarray, shape (nnz,)
    x : ndarray, shape (columns,)
    y : ndarray, shape (rows,)
        Written.
    """
    for i in prange(indptr.size - 1):
        total = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            total += values[k] * x[indices[k]]
        y[i] = total


def block_gauss_seidel(indptr, indices, blocks, inverse, x, before, b, chunks, forward):
    """One Gauss-Seidel sweep over the block rows of ``A x = b``, in place on ``x``: forward (rows in order)
    or backward. Forward then backward is the symmetric sweep a V-cycle for CG needs.

    The rows are swept in ``chunks`` (``chunks[c]`` to ``chunks[c + 1]``), in parallel: inside a chunk
    Gauss-Seidel, across chunks Jacobi (another chunk's values are read as they were before the sweep,
    from ``before``). With one chunk, ``[0, rows]``, it is plain Gauss-Seidel. Forward then backward stays
    symmetric: the splitting's explicit part, the blocks between chunks, is symmetric where ``A`` is.

    Parameters
    ----------
    indptr, indices : ndarray of int
    blocks : ndarray, shape (nnzb, 3, 3)
    inverse : ndarray, shape (rows, 3, 3)
        The diagonal blocks' inverses (:func:`inverse_diagonal_blocks`).
    x, b : ndarray, shape (3 rows,)
    before : ndarray, shape (3 rows,)
        Work space: ``x`` before the sweep (written).
    chunks : ndarray of int, shape (chunk count + 1,)
        Ascending block row bounds from 0 to ``rows``.
    forward : bool
    """
    before[:] = x
    for chunk in prange(chunks.size - 1):
        _sweep_rows(indptr, indices, blocks, inverse, x, before, b, chunks[chunk], chunks[chunk + 1], forward)


def _sweep_rows(indptr, indices, blocks, inverse, x, before, b, first, last, forward):
    """Gauss-Seidel over block rows ``first`` to ``last`` (exclusive), the others' values read from ``before``."""
    for step in range(last - first):
        i = first + step if forward else last - 1 - step
        r0, r1, r2 = b[3 * i], b[3 * i + 1], b[3 * i + 2]
        start, end = indptr[i], indptr[i + 1]
        for offset in range(end - start):
            # (backward, the blocks too: one descending stream through memory, which the prefetcher follows;
            # a row's blocks read ascending while the rows descend made the backward sweep 3x the forward one)
            k = start + offset if forward else end - 1 - offset
            j = indices[k]
            if j != i:
                a = blocks[k]
                source = x if first <= j < last else before
                x0, x1, x2 = source[3 * j], source[3 * j + 1], source[3 * j + 2]
                r0 -= a[0, 0] * x0 + a[0, 1] * x1 + a[0, 2] * x2
                r1 -= a[1, 0] * x0 + a[1, 1] * x1 + a[1, 2] * x2
                r2 -= a[2, 0] * x0 + a[2, 1] * x1 + a[2, 2] * x2
        d = inverse[i]
        x[3 * i] = d[0, 0] * r0 + d[0, 1] * r1 + d[0, 2] * r2
        x[3 * i + 1] = d[1, 0] * r0 + d[1, 1] * r1 + d[1, 2] * r2
        x[3 * i + 2] = d[2, 0] * r0 + d[2, 1] * r1 + d[2, 2] * r2


def cholesky_solve(lower, upper, b, x):
    """``x = (L L^T)^-1 b`` by two substitutions: ``lower`` is ``L`` and ``upper`` its transpose (each read along its
    rows), the coarsest level's factor (:class:`integrator.linalg.factorizations.CompiledMultigrid`)."""
    n = b.size
    for i in range(n):
        total = b[i]
        for k in range(i):
            total -= lower[i, k] * x[k]
        x[i] = total / lower[i, i]
    for i in range(n - 1, -1, -1):
        total = x[i]
        for k in range(i + 1, n):
            total -= upper[i, k] * x[k]
        x[i] = total / upper[i, i]


def v_cycle(a_indptr, a_indices, a_blocks, r_indptr, r_indices, r_blocks, p_indptr, p_indices, p_blocks, inverses,
            chunks, lower, upper, xs, bs, residuals, befores, coarse_b, coarse_x):
    """One V-cycle from zero, ``xs[0] = V bs[0]``: on each level but the coarsest a symmetric block Gauss-Seidel
    smoothing (forward, backward) before and after the coarse correction, the coarsest solved by its Cholesky factor.
    The same steps as :meth:`integrator.linalg.factorizations.MultigridHierarchy.v_cycle`, in one call: the
    threaded kernels' parallel regions follow each other without Python between them, where the workers would
    fall asleep (a V-cycle of cloth:100 took 2.2 ms back to back, CG's 4.7-5.3 ms an iteration with it).

    Parameters
    ----------
    a_indptr, a_indices, a_blocks, r_indptr, ..., p_blocks : tuples over the levels but the coarsest
        Each level's matrix ``A``, restriction ``R`` and prolongation ``P``, BSR of 3x3 blocks.
    inverses, chunks : tuples over the same levels
        The diagonal blocks' inverses (:func:`inverse_diagonal_blocks`) and the sweeps' chunks.
    lower, upper : ndarray, shape (coarse, coarse)
        The coarsest level's Cholesky factor and its transpose.
    xs, bs, residuals, befores : tuples of ndarray over the same levels
        Work space: each level's solution, right-hand side (``bs[0]`` read), residual and sweep copy.
    coarse_b, coarse_x : ndarray
        The coarsest level's right-hand side and solution (work space).
    """
    levels = len(a_indptr)
    for level in range(levels):
        x, b, residual = xs[level], bs[level], residuals[level]
        x[:] = 0.0
        _symmetric_sweep(a_indptr[level], a_indices[level], a_blocks[level], inverses[level], x, befores[level], b,
                         chunks[level])
        block_product(a_indptr[level], a_indices[level], a_blocks[level], x, residual)
        for i in range(b.size):
            residual[i] = b[i] - residual[i]
        coarser = bs[level + 1] if level + 1 < levels else coarse_b
        block_product(r_indptr[level], r_indices[level], r_blocks[level], residual, coarser)
    cholesky_solve(lower, upper, coarse_b, coarse_x)
    for level in range(levels - 1, -1, -1):
        x, residual = xs[level], residuals[level]
        coarser = xs[level + 1] if level + 1 < levels else coarse_x
        block_product(p_indptr[level], p_indices[level], p_blocks[level], coarser, residual)
        for i in range(x.size):
            x[i] += residual[i]
        _symmetric_sweep(a_indptr[level], a_indices[level], a_blocks[level], inverses[level], x, befores[level],
                         bs[level], chunks[level])


def _symmetric_sweep(indptr, indices, blocks, inverse, x, before, b, chunks):
    block_gauss_seidel(indptr, indices, blocks, inverse, x, before, b, chunks, True)
    block_gauss_seidel(indptr, indices, blocks, inverse, x, before, b, chunks, False)


def multigrid_cg(a_indptr, a_indices, a_blocks, r_indptr, r_indices, r_blocks, p_indptr, p_indices, p_blocks,
                 inverses, chunks, lower, upper, xs, bs, residuals, befores, coarse_b, coarse_x, b, x, atol, maxiter,
                 r, p, q):
    """CG on the finest level's matrix (``a_*[0]``) preconditioned by :func:`v_cycle`, in place on ``x`` (its start):
    ``(iterations, converged)``, stopping once ``|r| <= atol`` (the recursive residual: the caller checks the true
    one) or after ``maxiter`` iterations, or where ``p.Ap <= 0`` (not definite: not converged). scipy's ``cg``, its
    dot products in order (the same bits at every thread count), in one call.

    Parameters
    ----------
    (the V-cycle's, :func:`v_cycle`)
    b, x : ndarray, shape (n,)
    atol : float
    maxiter : int
    r, p, q : ndarray, shape (n,)
        Work space.
    """
    n = b.size
    block_product(a_indptr[0], a_indices[0], a_blocks[0], x, q)
    norm = 0.0
    for i in range(n):
        r[i] = b[i] - q[i]
        norm += r[i] * r[i]
    if math.sqrt(norm) <= atol:
        return 0, True
    rho_previous = 0.0
    z, right = xs[0], bs[0]
    for iteration in range(maxiter):
        for i in range(n):
            right[i] = r[i]
        v_cycle(a_indptr, a_indices, a_blocks, r_indptr, r_indices, r_blocks, p_indptr, p_indices, p_blocks, inverses,
                chunks, lower, upper, xs, bs, residuals, befores, coarse_b, coarse_x)
        rho = 0.0
        for i in range(n):
            rho += r[i] * z[i]
        if iteration == 0:
            for i in range(n):
                p[i] = z[i]
        else:
            beta = rho / rho_previous
            for i in range(n):
                p[i] = z[i] + beta * p[i]
        block_product(a_indptr[0], a_indices[0], a_blocks[0], p, q)
        pq = 0.0
        for i in range(n):
            pq += p[i] * q[i]
        if not pq > 0.0:
            return iteration + 1, False
        alpha = rho / pq
        norm = 0.0
        for i in range(n):
            x[i] += alpha * p[i]
            r[i] -= alpha * q[i]
            norm += r[i] * r[i]
        rho_previous = rho
        if math.sqrt(norm) <= atol:
            return iteration + 1, True
    return maxiter, False

"""Jacobi-preconditioned conjugate gradients on the CSR matrix the kernels assemble (large scenes)."""

import math

from .data import CG_FAILED, CG_ITERATIONS, OK


def csr_times(storage, indptr, indices, vector, offset, out, out_offset, n):
    """``out[out_offset + i] = sum_k A[i, k] vector[offset + k]`` for ``i < n``.

    Parameters
    ----------
    storage : ndarray, shape (>= nnz,)
        The CSR values of ``A`` first.
    indptr : ndarray of int64, shape (n + 1,)
    indices : ndarray of int64, shape (nnz,)
    vector, out : ndarray
        Read from ``offset`` and written from ``out_offset`` on (they may be ``storage``'s work space).
    """
    for i in range(n):
        total = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            total += storage[k] * vector[offset + indices[k]]
        out[out_offset + i] = total


def jacobi_preconditioner(storage, n, nnz, scene):
    """The Jacobi preconditioner, the inverse diagonal, into ``storage[nnz:nnz + n]``; OK or CG_FAILED.

    An SPD matrix has a positive diagonal: any other diagonal entry means CG does not apply.

    Parameters
    ----------
    storage : ndarray, shape (nnz + 6 n,)
        The CSR values (on ``scene``'s pattern) first.
    """
    indptr, indices = scene.csr_indptr, scene.csr_indices
    for i in range(n):
        diagonal = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            if indices[k] == i:
                diagonal = storage[k]
        if not diagonal > 0.0:
            return CG_FAILED
        storage[nnz + i] = 1.0 / diagonal
    return OK


def jacobi_cg(storage, n, nnz, scene, b):
    """Jacobi-preconditioned CG on the CSR matrix ``storage[:nnz]``, in place on ``b``: OK or CG_FAILED.

    Work space after the values: the inverse diagonal (made by
    :func:`jacobi_preconditioner`), then ``r``, ``z``, ``p``, ``q`` and a copy
    of ``b``. Starts from zero; stops when the recursive residual is below
    ``rtol |b|`` (the scene's :class:`CGSettings`), then checks the true
    residual, which can drift from the recursive one, to ``10 rtol``. Adds its
    iterations to the scene's counters.

    Parameters
    ----------
    storage : ndarray, shape (nnz + 6 n,)
    n, nnz : int
    scene : KernelScene
    b : ndarray, shape (n,)
        The right-hand side, replaced by the solution.
    """
    indptr, indices, counters = scene.csr_indptr, scene.csr_indices, scene.counters
    rtol, maxiter = scene.cg_settings.rtol, scene.cg_settings.max_iterations
    inverse = nnz
    r, z, p, q, original = nnz + n, nnz + 2 * n, nnz + 3 * n, nnz + 4 * n, nnz + 5 * n
    norm_b = 0.0
    for i in range(n):
        value = b[i]
        norm_b += value * value
        storage[r + i] = value
        storage[original + i] = value
        b[i] = 0.0
    norm_b = math.sqrt(norm_b)
    if norm_b == 0.0:
        return OK
    rz = 0.0
    for i in range(n):
        value = storage[inverse + i] * storage[r + i]
        storage[z + i] = value
        storage[p + i] = value
        rz += storage[r + i] * value
    target = rtol * norm_b
    for iteration in range(maxiter):
        csr_times(storage, indptr, indices, storage, p, storage, q, n)
        pq = 0.0
        for i in range(n):
            pq += storage[p + i] * storage[q + i]
        if not pq > 0.0:  # not positive definite (or a breakdown): CG does not apply
            counters[CG_ITERATIONS] += iteration + 1
            return CG_FAILED
        alpha = rz / pq
        norm_r = 0.0
        for i in range(n):
            b[i] += alpha * storage[p + i]
            value = storage[r + i] - alpha * storage[q + i]
            storage[r + i] = value
            norm_r += value * value
        if math.sqrt(norm_r) <= target:
            counters[CG_ITERATIONS] += iteration + 1
            csr_times(storage, indptr, indices, b, 0, storage, q, n)
            true = 0.0
            for i in range(n):
                difference = storage[original + i] - storage[q + i]
                true += difference * difference
            return OK if math.sqrt(true) <= 10.0 * target else CG_FAILED
        rz_new = 0.0
        for i in range(n):
            value = storage[inverse + i] * storage[r + i]
            storage[z + i] = value
            rz_new += storage[r + i] * value
        beta = rz_new / rz
        rz = rz_new
        for i in range(n):
            storage[p + i] = storage[z + i] + beta * storage[p + i]
    counters[CG_ITERATIONS] += maxiter
    return CG_FAILED


"""Jacobi-preconditioned conjugate gradients on the CSR matrix the kernels assemble (large scenes)."""

import math

from .data import (CG_CORRECTION, CG_FAILED, CG_ITERATIONS, CG_LOCAL_ERROR, CG_NEWEST_TAU, CG_OLDER_TAU,
                   CG_REMEMBERED, CG_SOLUTIONS, OK)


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


def jacobi_cg(storage, n, nnz, scene, b, tau):
    """Jacobi-preconditioned CG on the CSR matrix ``storage[:nnz]`` (at ``tau``), in place on ``b``: OK or
    CG_FAILED.

    Work space after the values: the inverse diagonal (made by
    :func:`jacobi_preconditioner`), then ``r``, ``z``, ``p``, ``q`` and a copy
    of ``b``. Stops when the recursive residual is below the target, then checks
    the true residual, which can drift from the recursive one, to 10 times the
    target. Adds its iterations to the scene's counters.

    The target is ``rtol |b|`` (the scene's :class:`CGSettings`), and CG starts
    from zero, unless the caller set ``scene.cg_memory[CG_LOCAL_ERROR]`` (a linearized
    implicit Euler step, first order): then a solve is only as exact as the step.
    The solution is the step's velocity change ``dv``, and implicit Euler's own
    error in ``v`` over a step is about half the change of ``dv`` from one step to
    the next, ``|dv_n - dv_{n-1}| / 2``. The residual bounds the solve's error by
    ``|e| <= |r| / m_min`` (the matrix ``M - tau D - tau^2 K`` is at least the
    mass, ``K`` and ``D`` definite), so with two solutions of the same ``tau``
    remembered, CG stops at ``|r| <= fraction m_min |dv_n - dv_{n-1}| / 2`` if
    that is looser than ``rtol |b|`` (but no looser than ``loosest |b|``, the scene's
    :class:`CGSettings`: the step's error is over every mode, and a stiff scene's fast
    ones would leave CG's error in the slow ones): the solve then errs by at most
    ``fraction`` of the step's own error. It starts from the remembered solutions' linear
    extrapolation (one of the same ``tau``: from it), the warm start. Solutions of
    other ``tau`` (a step redone in halves, and the step after them) measure the
    error too, by the change of the mean accelerations ``a = dv / tau`` between
    them: implicit Euler's error in ``v`` over a step ``tau`` is ``tau^2 |a'| / 2``
    with ``a'`` about ``|a_n - a_{n-1}| / ((tau_n + tau_{n-1}) / 2)``, which is the
    rule above where all three ``tau`` are equal; CG then starts from the newest
    solution scaled to ``tau`` (``tau a_n``). The memory is the interval's: the
    caller clears it at the interval's start, or sets it to the last interval's. While a Newton
    correction solves, ``CG_LOCAL_ERROR`` is :data:`CG_CORRECTION`: then to ``forcing |b|``, from zero,
    remembering nothing.

    Parameters
    ----------
    storage : ndarray, shape (nnz + 6 n,)
    n, nnz : int
    scene : KernelScene
    b : ndarray, shape (n,)
        The right-hand side, replaced by the solution.
    tau : float
    """
    indptr, indices, counters, memory = scene.csr_indptr, scene.csr_indices, scene.counters, scene.cg_memory
    rtol, maxiter = scene.cg_settings.rtol, scene.cg_settings.max_iterations
    r, q, original = nnz + n, nnz + 4 * n, nnz + 5 * n
    remembering = memory[CG_LOCAL_ERROR] > 0.0
    remembered = memory[CG_REMEMBERED] if remembering else 0.0
    newest_tau, older_tau = memory[CG_NEWEST_TAU], memory[CG_OLDER_TAU]
    # the start: 0 (zero), 1 (the newest solution times `scale`) or 2 (the extrapolation of two of this tau)
    known, scale = 0, 1.0
    if remembered >= 1:
        if newest_tau == tau:
            known = 2 if remembered >= 2 and older_tau == tau else 1
        else:
            known, scale = 1, tau / newest_tau
    across_taus = known != 2 and remembered >= 2  # (the error measured by the accelerations' change)
    newest, older = CG_SOLUTIONS, CG_SOLUTIONS + n
    norm_b = 0.0
    change = 0.0
    for i in range(n):
        value = b[i]
        norm_b += value * value
        storage[original + i] = value
        if known == 2:
            difference = memory[newest + i] - memory[older + i]
            change += difference * difference
            b[i] = memory[newest + i] + difference
        else:
            if across_taus:
                difference = memory[newest + i] / newest_tau - memory[older + i] / older_tau
                change += difference * difference
            b[i] = scale * memory[newest + i] if known == 1 else 0.0
    norm_b = math.sqrt(norm_b)
    if norm_b == 0.0:
        for i in range(n):
            b[i] = 0.0
        return OK
    target = rtol * norm_b
    if memory[CG_LOCAL_ERROR] == CG_CORRECTION:
        target = max(target, scene.cg_settings.forcing * norm_b)
    elif known == 2:
        target = max(target, min(memory[CG_LOCAL_ERROR] * math.sqrt(change), scene.cg_settings.loosest * norm_b))
    elif across_taus:
        error = 2.0 * tau * tau / (newest_tau + older_tau) * math.sqrt(change)
        target = max(target, min(memory[CG_LOCAL_ERROR] * error, scene.cg_settings.loosest * norm_b))
    if known:  # r = b - A x0
        csr_times(storage, indptr, indices, b, 0, storage, q, n)
        for i in range(n):
            storage[r + i] = storage[original + i] - storage[q + i]
    else:
        for i in range(n):
            storage[r + i] = storage[original + i]
    status = _iterate(storage, n, nnz, indptr, indices, counters, maxiter, target, b)
    if status == OK and remembering:
        for i in range(n):
            memory[older + i] = memory[newest + i]
            memory[newest + i] = b[i]
        memory[CG_OLDER_TAU] = memory[CG_NEWEST_TAU]
        memory[CG_NEWEST_TAU] = tau
        memory[CG_REMEMBERED] = min(memory[CG_REMEMBERED] + 1.0, 2.0)
    return status


def _iterate(storage, n, nnz, indptr, indices, counters, maxiter, target, b):
    """The CG iterations from the guess in ``b`` and its residual in the work space (:func:`jacobi_cg`)."""
    inverse = nnz
    r, z, p, q, original = nnz + n, nnz + 2 * n, nnz + 3 * n, nnz + 4 * n, nnz + 5 * n
    norm_r = 0.0
    for i in range(n):
        norm_r += storage[r + i] * storage[r + i]
    if math.sqrt(norm_r) <= target:
        return OK
    rz = 0.0
    for i in range(n):
        value = storage[inverse + i] * storage[r + i]
        storage[z + i] = value
        storage[p + i] = value
        rz += storage[r + i] * value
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


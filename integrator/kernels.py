"""Compiled kernels: a whole communication step of a mass-spring scene in one call.

This module is the compiled twin of the numpy path (:mod:`integrator.forces`,
:mod:`integrator.linear_implicit`, :mod:`integrator.methods`), written as
plain loops for numba and tested against it. It imports only numpy and math,
and no other module of the package: :mod:`integrator.compiled` loads this
file from a stable per-user folder so that numba's on-disk cache survives an
FMU's temporary folder (see there); here every function is undecorated.

Conventions
-----------
A scene travels as a :data:`Scene` tuple of plain arrays (built by
:func:`integrator.compiled.scene_arrays`); a state as ``y = (x, v)``, flat,
``2 ndof``; a weighted rate ``W = (F_x, M F_v)`` as in the core. The implicit
matrix ``M - tau df/dv - tau^2 df/dx`` of the free dofs lives in one flat
``storage`` array whose layout the scene's index maps give: dense
(row-major, ``n_free^2``), banded (LAPACK's factorization storage,
Fortran order, ``2 kl + ku + 1`` rows) or block tridiagonal (chains: the
particles' ``dim x dim`` blocks, see :func:`block_factor`). Nothing allocates per substep but
small work arrays made once per call.

Statuses (the return code of the interval drivers): :data:`OK`, or the
first failure, with which the Python side raises its ``StepFailure``.
"""

import math

import numpy as np

OK = 0
#: a zero pivot: the implicit matrix is singular
SINGULAR = 1
#: the state became non-finite
NOT_FINITE = 2
#: adaptive stepping: the step fell below the minimum
STEP_TOO_SMALL = 3
#: adaptive stepping: more trials than allowed
TOO_MANY_STEPS = 4
#: fixed extrapolation: the macro step still diverges after the last halving
DIVERGED = 5
#: conjugate gradients did not reach their tolerance (or the diagonal is not positive)
CG_FAILED = 6

DENSE, BANDED, BLOCK_TRIDIAGONAL, CSR = 0, 1, 2, 3


# -- forces and Jacobian blocks ---------------------------------------------------------

def add_forces(x, v, drag, scene, f):
    """``f`` (ndof) = the total force at ``(x, v)`` with the dragging force ``drag`` (dim)."""
    (pairs, spring, lines, line_data, mass, gravity, is_free, free_index, dim, handle, linear_damping,
     definite, slots, diagonal_slots, line_slots, csr_indptr, csr_indices, cg_settings, counters) = scene
    ndof = f.shape[0]
    for k in range(ndof):
        f[k] = gravity[k] - linear_damping * v[k]
    for s in range(pairs.shape[0]):
        a = pairs[s, 0] * dim
        b = pairs[s, 1] * dim
        stiffness, rest, damping = spring[s, 0], spring[s, 1], spring[s, 2]
        length2 = 0.0
        closing = 0.0
        for r in range(dim):
            d = x[a + r] - x[b + r]
            length2 += d * d
            closing += d * (v[a + r] - v[b + r])
        length = math.sqrt(length2)
        if length > 0.0:
            inverse = 1.0 / length
            scale = stiffness * (1.0 - rest * inverse) + damping * closing * inverse * inverse
        else:  # no direction: -k d (exact for zero rest length), no damping
            scale = stiffness
        for r in range(dim):
            force = scale * (x[a + r] - x[b + r])
            f[a + r] -= force
            f[b + r] += force
    for q in range(lines.shape[0]):
        p = lines[q] * dim
        stiffness = line_data[q, 2 * dim]
        along = 0.0
        for r in range(dim):
            along += (x[p + r] - line_data[q, r]) * line_data[q, dim + r]
        for r in range(dim):
            offset = x[p + r] - line_data[q, r] - along * line_data[q, dim + r]
            f[p + r] -= stiffness * offset
    if handle >= 0:
        for r in range(dim):
            f[handle * dim + r] += drag[r]


def spring_blocks(x, v, scene, K, D):
    """The springs' Jacobian blocks at ``(x, v)``: ``K[s] = df_i/dx_i``, ``D[s] = df_i/dv_i`` (dim x dim).

    The blocks at (i, j) and (j, i) are ``-K[s]``, at (j, j) ``K[s]``. Exact,
    or with ``definite`` the symmetric negative semi-definite approximation
    (compression clamped, the damping's position derivative dropped), as
    :func:`integrator.forces.spring_forces`.
    """
    (pairs, spring, lines, line_data, mass, gravity, is_free, free_index, dim, handle, linear_damping,
     definite, slots, diagonal_slots, line_slots, csr_indptr, csr_indices, cg_settings, counters) = scene
    u = np.empty(dim)
    pw = np.empty(dim)
    for s in range(pairs.shape[0]):
        a = pairs[s, 0] * dim
        b = pairs[s, 1] * dim
        stiffness, rest, damping = spring[s, 0], spring[s, 1], spring[s, 2]
        length2 = 0.0
        for r in range(dim):
            d = x[a + r] - x[b + r]
            length2 += d * d
        length = math.sqrt(length2)
        inverse = 1.0 / length if length > 0.0 else 0.0
        for r in range(dim):
            u[r] = (x[a + r] - x[b + r]) * inverse
        ratio = rest * inverse
        jacobian_ratio = min(ratio, 1.0) if definite else ratio
        transverse = -stiffness * (1.0 - jacobian_ratio)
        along = -stiffness * jacobian_ratio
        if damping == 0.0:
            for r in range(dim):
                for q in range(dim):
                    K[s, r, q] = (u[r] * u[q]) * along
                    D[s, r, q] = 0.0
                K[s, r, r] += transverse
            continue
        closing = 0.0
        for r in range(dim):
            closing += u[r] * (v[a + r] - v[b + r])
        for r in range(dim):
            pw[r] = (v[a + r] - v[b + r]) - closing * u[r]
        damp_x = not definite
        c_over_l = damping * inverse
        for r in range(dim):
            for q in range(dim):
                uu = u[r] * u[q]
                value = uu * along
                if r == q:
                    value += transverse
                if damp_x:
                    projector = (1.0 if r == q else 0.0) - uu
                    value -= c_over_l * (closing * projector + u[r] * pw[q])
                K[s, r, q] = value
                D[s, r, q] = -damping * uu


def dfdx_times(w, scene, K, out):
    """``out`` (ndof) = ``df/dx @ w`` from the spring blocks ``K`` and the penalty lines."""
    (pairs, spring, lines, line_data, mass, gravity, is_free, free_index, dim, handle, linear_damping,
     definite, slots, diagonal_slots, line_slots, csr_indptr, csr_indices, cg_settings, counters) = scene
    out[:] = 0.0
    for s in range(pairs.shape[0]):
        a = pairs[s, 0] * dim
        b = pairs[s, 1] * dim
        for r in range(dim):
            total = 0.0
            for q in range(dim):
                total += K[s, r, q] * (w[a + q] - w[b + q])
            out[a + r] += total
            out[b + r] -= total
    for q in range(lines.shape[0]):
        p = lines[q] * dim
        stiffness = line_data[q, 2 * dim]
        along = 0.0
        for r in range(dim):
            along += w[p + r] * line_data[q, dim + r]
        for r in range(dim):
            out[p + r] -= stiffness * (w[p + r] - along * line_data[q, dim + r])


def assemble(K, D, tau, scene, layout, storage):
    """``storage`` = ``M - tau df/dv - tau^2 df/dx`` of the free dofs, in the scene's layout."""
    (pairs, spring, lines, line_data, mass, gravity, is_free, free_index, dim, handle, linear_damping,
     definite, slots, diagonal_slots, line_slots, csr_indptr, csr_indices, cg_settings, counters) = scene
    used = layout[5] if layout[0] == BLOCK_TRIDIAGONAL else layout[4]  # (not the fallback copy and band)
    for k in range(used):
        storage[k] = 0.0
    tau2 = tau * tau
    ndof = mass.shape[0]
    for k in range(ndof):
        slot = diagonal_slots[k]
        if slot >= 0:
            storage[slot] += mass[k] + tau * linear_damping
    for s in range(pairs.shape[0]):
        for r in range(dim):
            for q in range(dim):
                # the (i, i) and (j, j) blocks get -value, (i, j) and (j, i) +value
                value = tau * D[s, r, q] + tau2 * K[s, r, q]
                entry = r * dim + q
                slot = slots[s, 0, entry]
                if slot >= 0:
                    storage[slot] -= value
                slot = slots[s, 1, entry]
                if slot >= 0:
                    storage[slot] += value
                slot = slots[s, 2, entry]
                if slot >= 0:
                    storage[slot] += value
                slot = slots[s, 3, entry]
                if slot >= 0:
                    storage[slot] -= value
    for q in range(lines.shape[0]):
        stiffness = line_data[q, 2 * dim]
        for r in range(dim):
            for c in range(dim):
                slot = line_slots[q, r * dim + c]
                if slot >= 0:
                    projector = (1.0 if r == c else 0.0) - line_data[q, dim + r] * line_data[q, dim + c]
                    storage[slot] += tau2 * stiffness * projector


# -- LU factorizations with partial pivoting ------------------------------------------------

def band_factor(storage, n, kl, ku, pivots):
    """LU of a band matrix in LAPACK's factorization storage (as ``dgbtf2``); returns :data:`OK` or SINGULAR.

    ``A[r, c]`` is ``storage[c * ldab + kl + ku + r - c]``, ``ldab = 2 kl + ku + 1``;
    the first ``kl`` rows of each column take the fill-in of the row interchanges.
    ``pivots`` has ``n + 1`` entries: the last says whether any rows were
    interchanged (without, ``U`` keeps the upper bandwidth ``ku``, and the solve
    skips the ``kl`` fill-in diagonals).
    """
    ldab = 2 * kl + ku + 1
    offset = kl + ku
    last = 0  # the last column touched by an interchange so far
    pivots[n] = 0
    for j in range(n):
        bottom = min(n - 1, j + kl)
        pivot_row = j
        best = abs(storage[j * ldab + offset])
        for r in range(j + 1, bottom + 1):
            value = abs(storage[j * ldab + offset + r - j])
            if value > best:
                best, pivot_row = value, r
        pivots[j] = pivot_row
        if best == 0.0:
            return SINGULAR
        last = max(last, min(n - 1, pivot_row + ku))
        if pivot_row != j:
            pivots[n] = 1
            for c in range(j, last + 1):
                top = c * ldab + offset - c
                storage[top + j], storage[top + pivot_row] = storage[top + pivot_row], storage[top + j]
        # the multipliers (column j below the diagonal, contiguous), then the update column by
        # column: each column's rows are contiguous in the storage, so the inner loop streams
        column_j = j * ldab + offset - j
        diagonal = storage[column_j + j]
        for r in range(j + 1, bottom + 1):
            storage[column_j + r] /= diagonal
        for c in range(j + 1, last + 1):
            top = c * ldab + offset - c
            pivot_value = storage[top + j]
            if pivot_value != 0.0:
                for r in range(j + 1, bottom + 1):
                    storage[top + r] -= storage[column_j + r] * pivot_value
    return OK


def band_solve(storage, n, kl, ku, pivots, b):
    """Solve with the factors of :func:`band_factor`, in place on ``b`` (n).

    (The loop-invariant ``b[j]`` is held in a local: written as ``b[r] -= a * b[j]``
    the compiler must assume ``b[r]`` may be ``b[j]`` and reloads it, 4x slower.)
    """
    ldab = 2 * kl + ku + 1
    offset = kl + ku
    swapped = pivots[n] != 0
    for j in range(n):
        if swapped:
            p = pivots[j]
            if p != j:
                held = b[j]
                b[j] = b[p]
                b[p] = held
        value = b[j]
        if value != 0.0:
            base = j * ldab + offset - j
            for r in range(j + 1, min(n - 1, j + kl) + 1):
                b[r] -= storage[base + r] * value
    upper = kl + ku if swapped else ku
    for j in range(n - 1, -1, -1):
        base = j * ldab + offset - j
        value = b[j] / storage[base + j]
        b[j] = value
        if value != 0.0:
            for r in range(max(0, j - upper), j):
                b[r] -= storage[base + r] * value


def dense_factor(storage, n, pivots):
    """LU with partial pivoting of a dense row-major ``n x n`` matrix, in place; OK or SINGULAR (``pivots``: n + 1)."""
    for j in range(n):
        pivot_row = j
        best = abs(storage[j * n + j])
        for r in range(j + 1, n):
            value = abs(storage[r * n + j])
            if value > best:
                best, pivot_row = value, r
        pivots[j] = pivot_row
        if best == 0.0:
            return SINGULAR
        if pivot_row != j:
            for c in range(n):
                storage[j * n + c], storage[pivot_row * n + c] = storage[pivot_row * n + c], storage[j * n + c]
        diagonal = storage[j * n + j]
        for r in range(j + 1, n):
            multiplier = storage[r * n + j] / diagonal
            storage[r * n + j] = multiplier
            if multiplier != 0.0:
                for c in range(j + 1, n):
                    storage[r * n + c] -= multiplier * storage[j * n + c]
    return OK


def dense_solve(storage, n, pivots, b):
    """Solve with the factors of :func:`dense_factor`, in place on ``b``."""
    for j in range(n):
        p = pivots[j]
        if p != j:
            held = b[j]
            b[j] = b[p]
            b[p] = held
    for r in range(n):
        total = b[r]
        row = r * n
        for c in range(r):
            total -= storage[row + c] * b[c]
        b[r] = total
    for r in range(n - 1, -1, -1):
        total = b[r]
        row = r * n
        for c in range(r + 1, n):
            total -= storage[row + c] * b[c]
        b[r] = total / storage[row + r]


def invert_block(storage, start, dim, work):
    """Invert the ``dim x dim`` row-major block at ``storage[start:]`` in place.

    2x2 and 3x3 by the adjugate (no branches, the common blocks of 2-D and 3-D
    particles), larger by Gauss-Jordan with partial pivoting. Returns False
    when the block is nearly singular (its determinant below
    :data:`BLOCK_PIVOT_LIMIT` of the product of its row norms, or a pivot below
    that fraction of the largest entry): the caller falls back to banded LU.
    """
    if dim == 3:
        a00, a01, a02 = storage[start], storage[start + 1], storage[start + 2]
        a10, a11, a12 = storage[start + 3], storage[start + 4], storage[start + 5]
        a20, a21, a22 = storage[start + 6], storage[start + 7], storage[start + 8]
        c00 = a11 * a22 - a12 * a21
        c01 = a12 * a20 - a10 * a22
        c02 = a10 * a21 - a11 * a20
        det = a00 * c00 + a01 * c01 + a02 * c02
        scale = (math.sqrt(a00 * a00 + a01 * a01 + a02 * a02) * math.sqrt(a10 * a10 + a11 * a11 + a12 * a12)
                 * math.sqrt(a20 * a20 + a21 * a21 + a22 * a22))
        if not abs(det) > BLOCK_PIVOT_LIMIT * scale:
            return False
        inverse = 1.0 / det
        storage[start] = c00 * inverse
        storage[start + 1] = (a02 * a21 - a01 * a22) * inverse
        storage[start + 2] = (a01 * a12 - a02 * a11) * inverse
        storage[start + 3] = c01 * inverse
        storage[start + 4] = (a00 * a22 - a02 * a20) * inverse
        storage[start + 5] = (a02 * a10 - a00 * a12) * inverse
        storage[start + 6] = c02 * inverse
        storage[start + 7] = (a01 * a20 - a00 * a21) * inverse
        storage[start + 8] = (a00 * a11 - a01 * a10) * inverse
        return True
    if dim == 2:
        a00, a01, a10, a11 = storage[start], storage[start + 1], storage[start + 2], storage[start + 3]
        det = a00 * a11 - a01 * a10
        scale = math.sqrt(a00 * a00 + a01 * a01) * math.sqrt(a10 * a10 + a11 * a11)
        if not abs(det) > BLOCK_PIVOT_LIMIT * scale:
            return False
        inverse = 1.0 / det
        storage[start] = a11 * inverse
        storage[start + 1] = -a01 * inverse
        storage[start + 2] = -a10 * inverse
        storage[start + 3] = a00 * inverse
        return True
    largest = 0.0
    for r in range(dim):
        for c in range(dim):
            value = storage[start + r * dim + c]
            work[r, c] = value
            work[r, dim + c] = 1.0 if r == c else 0.0
            largest = max(largest, abs(value))
    for j in range(dim):
        pivot_row = j
        best = abs(work[j, j])
        for r in range(j + 1, dim):
            if abs(work[r, j]) > best:
                best, pivot_row = abs(work[r, j]), r
        if not best > BLOCK_PIVOT_LIMIT * largest:
            return False
        if pivot_row != j:
            for c in range(2 * dim):
                held = work[j, c]
                work[j, c] = work[pivot_row, c]
                work[pivot_row, c] = held
        pivot = work[j, j]
        for c in range(2 * dim):
            work[j, c] /= pivot
        for r in range(dim):
            if r != j:
                factor_ = work[r, j]
                if factor_ != 0.0:
                    for c in range(2 * dim):
                        work[r, c] -= factor_ * work[j, c]
    for r in range(dim):
        for c in range(dim):
            storage[start + r * dim + c] = work[r, dim + c]
    return True


#: A pivot block this close to singular (relative determinant, or pivot) makes the
#: block LU give up: the matrix is factorized as a band, with partial pivoting.
BLOCK_PIVOT_LIMIT = 1e-10


def block_factor(storage, blocks, dim):
    """Block LU of a block-tridiagonal matrix (no interchanges between blocks); OK or SINGULAR.

    Block ``(i, i-1)``, ``(i, i)``, ``(i, i+1)`` is at ``((i * 3 + w) * dim + r) * dim + c`` for
    ``w = 0, 1, 2``. Afterwards the sub-diagonal blocks hold ``L_i = A_{i,i-1} D_{i-1}^-1`` and
    the diagonal ones ``D_i^-1`` of the Schur complements: each block row of a solve then
    depends on the previous one through ``dim`` independent dot products, where a
    pointwise band LU chains every row to the last (the substitution is latency-bound).
    """
    work = np.empty((dim, 2 * dim))
    product = np.empty((dim, dim))
    size = dim * dim
    for i in range(blocks):
        diagonal = (i * 3 + 1) * size
        if i > 0:
            sub = (i * 3) * size
            inverse = ((i - 1) * 3 + 1) * size
            upper = ((i - 1) * 3 + 2) * size
            if dim == 3:
                _schur3(storage, sub, inverse, upper, diagonal)
            else:
                for r in range(dim):
                    for c in range(dim):
                        total = 0.0
                        for t in range(dim):
                            total += storage[sub + r * dim + t] * storage[inverse + t * dim + c]
                        product[r, c] = total
                for r in range(dim):
                    for c in range(dim):
                        storage[sub + r * dim + c] = product[r, c]
                        total = 0.0
                        for t in range(dim):
                            total += product[r, t] * storage[upper + t * dim + c]
                        storage[diagonal + r * dim + c] -= total
        if not invert_block(storage, diagonal, dim, work):
            return SINGULAR
    return OK


def _schur3(storage, sub, inverse, upper, diagonal):
    """3x3 blocks: ``L = S D^-1`` into ``S``'s place and ``D_next -= L U``, unrolled (the common case)."""
    s00, s01, s02 = storage[sub], storage[sub + 1], storage[sub + 2]
    s10, s11, s12 = storage[sub + 3], storage[sub + 4], storage[sub + 5]
    s20, s21, s22 = storage[sub + 6], storage[sub + 7], storage[sub + 8]
    d00, d01, d02 = storage[inverse], storage[inverse + 1], storage[inverse + 2]
    d10, d11, d12 = storage[inverse + 3], storage[inverse + 4], storage[inverse + 5]
    d20, d21, d22 = storage[inverse + 6], storage[inverse + 7], storage[inverse + 8]
    l00 = s00 * d00 + s01 * d10 + s02 * d20
    l01 = s00 * d01 + s01 * d11 + s02 * d21
    l02 = s00 * d02 + s01 * d12 + s02 * d22
    l10 = s10 * d00 + s11 * d10 + s12 * d20
    l11 = s10 * d01 + s11 * d11 + s12 * d21
    l12 = s10 * d02 + s11 * d12 + s12 * d22
    l20 = s20 * d00 + s21 * d10 + s22 * d20
    l21 = s20 * d01 + s21 * d11 + s22 * d21
    l22 = s20 * d02 + s21 * d12 + s22 * d22
    storage[sub], storage[sub + 1], storage[sub + 2] = l00, l01, l02
    storage[sub + 3], storage[sub + 4], storage[sub + 5] = l10, l11, l12
    storage[sub + 6], storage[sub + 7], storage[sub + 8] = l20, l21, l22
    u00, u01, u02 = storage[upper], storage[upper + 1], storage[upper + 2]
    u10, u11, u12 = storage[upper + 3], storage[upper + 4], storage[upper + 5]
    u20, u21, u22 = storage[upper + 6], storage[upper + 7], storage[upper + 8]
    storage[diagonal] -= l00 * u00 + l01 * u10 + l02 * u20
    storage[diagonal + 1] -= l00 * u01 + l01 * u11 + l02 * u21
    storage[diagonal + 2] -= l00 * u02 + l01 * u12 + l02 * u22
    storage[diagonal + 3] -= l10 * u00 + l11 * u10 + l12 * u20
    storage[diagonal + 4] -= l10 * u01 + l11 * u11 + l12 * u21
    storage[diagonal + 5] -= l10 * u02 + l11 * u12 + l12 * u22
    storage[diagonal + 6] -= l20 * u00 + l21 * u10 + l22 * u20
    storage[diagonal + 7] -= l20 * u01 + l21 * u11 + l22 * u21
    storage[diagonal + 8] -= l20 * u02 + l21 * u12 + l22 * u22


def block_solve(storage, blocks, dim, b):
    """Solve with the factors of :func:`block_factor`, in place on ``b``."""
    size = dim * dim
    temporary = np.empty(dim)
    for i in range(1, blocks):
        sub = (i * 3) * size
        previous = (i - 1) * dim
        for r in range(dim):
            total = b[i * dim + r]
            for c in range(dim):
                total -= storage[sub + r * dim + c] * b[previous + c]
            b[i * dim + r] = total
    for i in range(blocks - 1, -1, -1):
        inverse = (i * 3 + 1) * size
        for r in range(dim):
            total = b[i * dim + r]
            if i < blocks - 1:
                upper = (i * 3 + 2) * size
                for c in range(dim):
                    total -= storage[upper + r * dim + c] * b[(i + 1) * dim + c]
            temporary[r] = total
        for r in range(dim):
            total = 0.0
            for c in range(dim):
                total += storage[inverse + r * dim + c] * temporary[c]
            b[i * dim + r] = total


def csr_times(storage, indptr, indices, vector, offset, out, out_offset, n):
    """``out[out_offset + i] = sum_k A[i, k] vector[offset + k]`` for the CSR matrix ``storage[:nnz]``."""
    for i in range(n):
        total = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            total += storage[k] * vector[offset + indices[k]]
        out[out_offset + i] = total


def jacobi_cg(storage, n, nnz, scene, b):
    """Jacobi-preconditioned CG on the CSR matrix ``storage[:nnz]``, in place on ``b``: OK or CG_FAILED.

    Work space after the values: the inverse diagonal (made by :func:`factor`),
    then ``r``, ``z``, ``p``, ``q`` and a copy of ``b``. Starts from zero; stops
    when the recursive residual is below ``rtol |b|`` (the scene's CG
    settings), then checks the true residual, which can drift from the
    recursive one, to ``10 rtol``. Adds its iterations to the scene's counters.
    """
    indptr, indices, settings, counters = scene[15], scene[16], scene[17], scene[18]
    rtol, maxiter = settings[0], int(settings[1])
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
            counters[0] += iteration + 1
            return CG_FAILED
        alpha = rz / pq
        norm_r = 0.0
        for i in range(n):
            b[i] += alpha * storage[p + i]
            value = storage[r + i] - alpha * storage[q + i]
            storage[r + i] = value
            norm_r += value * value
        if math.sqrt(norm_r) <= target:
            counters[0] += iteration + 1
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
    counters[0] += maxiter
    return CG_FAILED


def factor(storage, layout, pivots, scene):
    """Factorize ``storage`` in its ``layout = (kind, n, kl, ku, size, block size, dim)``.

    Block-tridiagonal storage is ``[blocks | their copy | a band]``: when the
    block LU meets a nearly singular pivot block (possible with the exact
    Jacobian of compressed springs), the copy is laid out as a band and
    factorized with partial pivoting, and ``pivots[n + 1]`` says so.
    """
    kind, n, kl, ku = layout[0], layout[1], layout[2], layout[3]
    if kind == BANDED:
        return band_factor(storage, n, kl, ku, pivots)
    if kind == CSR:
        # the Jacobi preconditioner: the inverse diagonal (positive for an SPD matrix)
        nnz = layout[5]
        indptr, indices = scene[15], scene[16]
        for i in range(n):
            diagonal = 0.0
            for k in range(indptr[i], indptr[i + 1]):
                if indices[k] == i:
                    diagonal = storage[k]
            if not diagonal > 0.0:
                return CG_FAILED
            storage[nnz + i] = 1.0 / diagonal
        return OK
    if kind == BLOCK_TRIDIAGONAL:
        block_size, dim = layout[5], layout[6]
        blocks = n // dim
        for k in range(block_size):
            storage[block_size + k] = storage[k]
        pivots[n + 1] = 0
        if block_factor(storage, blocks, dim) == OK:
            return OK
        pivots[n + 1] = 1
        band = 2 * block_size
        ldab = 2 * kl + ku + 1
        for k in range(band, storage.shape[0]):
            storage[k] = 0.0
        size = dim * dim
        for i in range(blocks):
            for w in range(3):
                j = i + w - 1
                if j < 0 or j >= blocks:
                    continue
                for r in range(dim):
                    for c in range(dim):
                        row, column = i * dim + r, j * dim + c
                        storage[band + column * ldab + kl + ku + row - column] = \
                            storage[block_size + (i * 3 + w) * size + r * dim + c]
        return band_factor(storage[band:], n, kl, ku, pivots)
    return dense_factor(storage, n, pivots)


def substitute(storage, layout, pivots, scene, b):
    """Solve with the factorization of :func:`factor`, in place on ``b``; OK, or CG_FAILED for CG."""
    kind, n, kl, ku = layout[0], layout[1], layout[2], layout[3]
    if kind == BANDED:
        band_solve(storage, n, kl, ku, pivots, b)
    elif kind == BLOCK_TRIDIAGONAL:
        if pivots[n + 1]:
            band_solve(storage[2 * layout[5]:], n, kl, ku, pivots, b)
        else:
            block_solve(storage, n // layout[6], layout[6], b)
    elif kind == CSR:
        return jacobi_cg(storage, n, layout[5], scene, b)
    else:
        dense_solve(storage, n, pivots, b)
    return OK


# -- the adaptive drivers' shared decisions -------------------------------------------------

def pi_decision(err, trial, memory, after_rejection, exponent):
    """:class:`integrator.control.PIController`'s verdict: ``(accept, next step, error memory)``."""
    if err <= 1.0:
        if err == 0.0:
            growth = 5.0
        elif memory > 0.0 and not after_rejection:
            growth = 0.9 * err ** (-0.7 * exponent) * memory ** (0.4 * exponent)
        else:
            growth = 0.9 * err ** -exponent
        growth = min(5.0, max(0.2, growth))
        if after_rejection:
            growth = min(growth, 1.0)
        return True, trial * growth, max(err, 1e-10)
    shrink = 0.2 if not math.isfinite(err) else max(0.2, 0.9 * err ** -exponent)
    return False, trial * shrink, memory


def trial_step(interval, elapsed, dt):
    """``(last, trial)``: the next step to try, shortened to end exactly at the interval's end."""
    remaining = interval - elapsed
    last = dt >= remaining * (1.0 - 1e-12)
    return last, (remaining if last else dt)


def next_step_size(accept, proposed, trial, dt, last, h_max):
    """:func:`integrator.advance.advance_adaptive`'s next step: an accepted, shortened last step grows from ``dt``."""
    if accept:
        return min(h_max, max(trial, dt if last else 0.0) * (proposed / trial))
    return proposed


# -- the core: a linearization and its stage solves --------------------------------------

def weighted_rate(y, drag, scene, f, rate):
    """``rate`` (2 ndof) = ``(v, f(x, v))`` at ``y``; ``f`` is work space (ndof)."""
    n = f.shape[0]
    add_forces(y[:n], y[n:], drag, scene, f)
    for k in range(n):
        rate[k] = y[n + k]
        rate[n + k] = f[k]


def stage_solve(W, tau, storage, layout, pivots, scene, K, full, free, out):
    """``out`` = ``K`` with ``(I - tau J) K = F`` for the weighted ``W``; returns whether anything was solved.

    ``K_v`` from ``(M - tau df/dv - tau^2 df/dx) K_v = W_v + tau df/dx W_x`` on the
    free dofs (zero on pinned ones), ``K_x = W_x + tau K_v``. An exactly zero
    right-hand side (at rest in equilibrium) solves nothing.
    """
    free_index = scene[7]
    n = full.shape[0]
    dfdx_times(W[:n], scene, K, full)
    nonzero = False
    for k in range(n):
        i = free_index[k]
        if i >= 0:
            value = W[n + k] + tau * full[k]
            free[i] = value
            if value != 0.0:
                nonzero = True
    if nonzero and substitute(storage, layout, pivots, scene, free) != OK:
        # CG failed: say so in the counters and poison the stage, so that a fixed step
        # fails (the Python side then takes the numpy path, which falls back to SuperLU)
        # and an adaptive one is rejected and retried smaller
        scene[18][1] += 1
        for i in range(free.shape[0]):
            free[i] = math.nan
    for k in range(n):
        i = free_index[k]
        kv = free[i] if (i >= 0 and nonzero) else 0.0
        out[n + k] = kv
        out[k] = W[k] + tau * kv
    return nonzero


def weight_into(dy, mass, out):
    """``out`` = ``(dy_x, M dy_v)``: an increment in the weighted form of a rate."""
    n = mass.shape[0]
    for k in range(n):
        out[k] = dy[k]
        out[n + k] = mass[k] * dy[n + k]


def finite(y):
    for k in range(y.shape[0]):
        if not math.isfinite(y[k]):
            return False
    return True


def rosenbrock_stages(y, h, stages, drag, scene, layout, a, c, gamma, new_rate, coupled, K, storage, pivots,
                      f, U, rate, point, rhs, coupling, weighted, full, free):
    """The first ``stages`` stages ``U`` of a Rosenbrock step from ``y`` (its Jacobian blocks and factors given).

    Returns whether any stage solved something (else the step was at rest).
    """
    n2 = y.shape[0]
    mass = scene[4]
    tau = gamma * h
    solved = False
    weighted_rate(y, drag, scene, f, rate)
    for i in range(stages):
        if i > 0 and new_rate[i]:
            for k in range(n2):
                total = y[k]
                for j in range(i):
                    total += a[i, j] * U[j, k]
                point[k] = total
            weighted_rate(point, drag, scene, f, rate)
        if coupled[i]:
            for k in range(n2):
                total = 0.0
                for j in range(i):
                    total += c[i, j] * U[j, k]
                coupling[k] = total / h
            weight_into(coupling, mass, weighted)
            for k in range(n2):
                rhs[k] = tau * (rate[k] + weighted[k])
        else:
            for k in range(n2):
                rhs[k] = tau * rate[k]
        if stage_solve(rhs, tau, storage, layout, pivots, scene, K, full, free, U[i]):
            solved = True
    return solved


def rosenbrock_fixed(y, steps, h, drag, scene, layout, a, c, m, e, gamma, new_rate, coupled, solution_stages,
                     guard, guard_limit, max_halvings):
    """``steps`` Rosenbrock steps of ``h`` from ``y`` (2 ndof), in place; ``(status, steps done, rejected, at rest)``.

    The tableau in transformed form as arrays (:class:`integrator.methods.rosenbrock.RosenbrockTableau`);
    only the first ``solution_stages`` stages are taken. With ``guard`` (the
    estimate ``e`` among those stages) a piece whose estimate exceeds
    ``guard_limit (1 + |y0|)`` is redone as two halves, depth first, at most
    ``max_halvings`` deep: ``RosenbrockMethod._guarded``, as a stack.
    """
    n2 = y.shape[0]
    n = n2 // 2
    springs, dim = scene[0].shape[0], scene[8]
    f = np.empty(n)
    K, D = np.empty((springs, dim, dim)), np.empty((springs, dim, dim))
    U = np.empty((solution_stages, n2))
    rate, point, rhs, coupling, weighted = np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2)
    y1 = np.empty(n2)
    full, free = np.empty(n), np.empty(layout[1])
    storage = np.empty(layout[4])
    pivots = np.empty(layout[1] + 2, dtype=np.int64)
    sizes = np.empty(max_halvings + 2)
    depths = np.empty(max_halvings + 2, dtype=np.int64)
    solved = False
    rejected = 0
    for step in range(steps):
        top = 0
        sizes[0], depths[0] = h, 0
        while top >= 0:
            piece, depth = sizes[top], depths[top]
            spring_blocks(y[:n], y[n:], scene, K, D)
            assemble(K, D, gamma * piece, scene, layout, storage)
            status = factor(storage, layout, pivots, scene)
            if status != OK:
                return SINGULAR, step, rejected, not solved
            if rosenbrock_stages(y, piece, solution_stages, drag, scene, layout, a, c, gamma, new_rate, coupled, K,
                                 storage, pivots, f, U, rate, point, rhs, coupling, weighted, full, free):
                solved = True
            size = 0.0
            for k in range(n2):
                total = y[k]
                for i in range(solution_stages):
                    total += m[i] * U[i, k]
                y1[k] = total
                if guard:
                    estimate = 0.0
                    for i in range(solution_stages):
                        estimate += e[i] * U[i, k]
                    size = max(size, abs(estimate) / (1.0 + abs(y[k])))
            if guard and not (size <= guard_limit):  # (a NaN estimate counts as too large)
                if depth >= max_halvings:
                    return DIVERGED, step, rejected, not solved
                rejected += 1
                sizes[top], depths[top] = 0.5 * piece, depth + 1
                top += 1
                sizes[top], depths[top] = 0.5 * piece, depth + 1
                continue
            for k in range(n2):
                y[k] = y1[k]
            top -= 1
        if not finite(y):
            return NOT_FINITE, step, rejected, not solved
    return OK, steps, rejected, not solved


def rosenbrock_adaptive(y, interval, h_max, first_step, previous_error, tolerance, drag, scene, layout, a, c, m, e,
                        gamma, new_rate, coupled, stages, solution_stages, filter_error, error_order,
                        min_step_fraction, max_trials):
    """Adaptive Rosenbrock stepping over ``interval`` with PI control, in place.

    The kernel twin of :func:`integrator.advance.advance_adaptive` with
    :class:`~integrator.control.PIController`, decision for decision.
    Returns ``(status, accepted, rejected, next step, last error)``.
    """
    n2 = y.shape[0]
    n = n2 // 2
    mass = scene[4]
    springs, dim = scene[0].shape[0], scene[8]
    f = np.empty(n)
    K, D = np.empty((springs, dim, dim)), np.empty((springs, dim, dim))
    U = np.empty((stages, n2))
    rate, point, rhs, coupling, weighted = np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2)
    y1, estimate, filtered = np.empty(n2), np.empty(n2), np.empty(n2)
    full, free = np.empty(n), np.empty(layout[1])
    storage = np.empty(layout[4])
    pivots = np.empty(layout[1] + 2, dtype=np.int64)
    exponent = 1.0 / (error_order + 1)
    dt = min(first_step, h_max)
    memory = previous_error
    elapsed = 0.0
    accepted = rejected = 0
    after_rejection = False
    while elapsed < interval:
        last, trial = trial_step(interval, elapsed, dt)
        spring_blocks(y[:n], y[n:], scene, K, D)
        assemble(K, D, gamma * trial, scene, layout, storage)
        if factor(storage, layout, pivots, scene) != OK:
            accept, next_step, next_error = False, trial * 0.2, memory
        else:
            rosenbrock_stages(y, trial, stages, drag, scene, layout, a, c, gamma, new_rate, coupled, K, storage,
                              pivots, f, U, rate, point, rhs, coupling, weighted, full, free)
            for k in range(n2):
                total = y[k]
                for i in range(solution_stages):
                    total += m[i] * U[i, k]
                y1[k] = total
                total = 0.0
                for i in range(stages):
                    total += e[i] * U[i, k]
                estimate[k] = total
            if filter_error:
                weight_into(estimate, mass, weighted)
                stage_solve(weighted, gamma * trial, storage, layout, pivots, scene, K, full, free, filtered)
                err = scaled_error(filtered, y, y1, tolerance)
            else:
                err = scaled_error(estimate, y, y1, tolerance)
            accept, next_step, next_error = pi_decision(err, trial, memory, after_rejection, exponent)
        dt = next_step_size(accept, next_step, trial, dt, last, h_max)
        if accept:
            for k in range(n2):
                y[k] = y1[k]
            elapsed = interval if last else elapsed + trial
            accepted += 1
            memory = next_error
            after_rejection = False
        else:
            rejected += 1
            after_rejection = True
            if dt < min_step_fraction * interval:
                return STEP_TOO_SMALL, accepted, rejected, dt, memory
        if accepted + rejected > max_trials:
            return TOO_MANY_STEPS, accepted, rejected, dt, memory
    return OK, accepted, rejected, dt, memory


def bdf2_fixed(y, steps, h, drag, scene, layout, a, c, m, gamma, new_rate, coupled, startup_stages):
    """BDF2 over ``steps`` steps of ``h``, in place, the first an SDIRK2 step (its tableau given); ``(status, done, at rest)``."""
    n2 = y.shape[0]
    n = n2 // 2
    mass = scene[4]
    springs, dim = scene[0].shape[0], scene[8]
    before = y.copy()
    status, done, _, at_rest = rosenbrock_fixed(y, 1, h, drag, scene, layout, a, c, m, m, gamma, new_rate, coupled,
                                                startup_stages, False, 1.0, 0)
    if status != OK or steps == 1:
        return status, done, at_rest
    f = np.empty(n)
    K, D = np.empty((springs, dim, dim)), np.empty((springs, dim, dim))
    rate, difference, weighted, stage = np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2)
    full, free = np.empty(n), np.empty(layout[1])
    storage = np.empty(layout[4])
    pivots = np.empty(layout[1] + 2, dtype=np.int64)
    tau = 2.0 * h / 3.0
    solved = not at_rest
    for step in range(1, steps):
        weighted_rate(y, drag, scene, f, rate)
        spring_blocks(y[:n], y[n:], scene, K, D)
        assemble(K, D, tau, scene, layout, storage)
        if factor(storage, layout, pivots, scene) != OK:
            return SINGULAR, step, not solved
        for k in range(n2):
            difference[k] = (y[k] - before[k]) / (2.0 * h)
        weight_into(difference, mass, weighted)
        for k in range(n2):
            weighted[k] = rate[k] + weighted[k]
        if stage_solve(weighted, tau, storage, layout, pivots, scene, K, full, free, stage):
            solved = True
        for k in range(n2):
            before[k] = y[k]
            y[k] = y[k] + tau * stage[k]
        if not finite(y):
            return NOT_FINITE, step, not solved
    return OK, steps, not solved


def explicit_fixed(y, steps, h, drag, scene, symplectic):
    """Explicit (``x += h v0``, ``v += h a0``) or symplectic Euler (``v += h a0``, ``x += h v1``), in place."""
    n2 = y.shape[0]
    n = n2 // 2
    mass, free_index = scene[4], scene[7]
    f = np.empty(n)
    for step in range(steps):
        add_forces(y[:n], y[n:], drag, scene, f)
        for k in range(n):
            dv = f[k] / mass[k] * h if free_index[k] >= 0 else 0.0
            if symplectic:
                y[n + k] += dv
                y[k] += h * y[n + k]
            else:
                y[k] += h * y[n + k]
                y[n + k] += dv
        if not finite(y):
            return NOT_FINITE, step, False
    return OK, steps, False


# -- the extrapolated Euler ----------------------------------------------------------------

def extrapolation_row(j, y0, rate0, H, drag, scene, layout, K, D, storage, pivots, f, rate, y, delta, first,
                      correction, weighted, full, free, check_stability, scale):
    """``T_j1`` into ``y``: ``j`` linearly implicit Euler substeps of ``H / j``; returns a status.

    Factorizes ``(M - tau D - tau^2 K)`` for ``tau = H / j`` into ``storage``. With
    ``check_stability`` the simplified-Newton correction of the first substep must
    not exceed it (in ``scale``): else DIVERGED (the frozen Jacobian fails).
    """
    n2 = y0.shape[0]
    mass = scene[4]
    dt = H / j
    assemble(K, D, dt, scene, layout, storage)
    if factor(storage, layout, pivots, scene) != OK:
        return SINGULAR
    for k in range(n2):
        y[k] = y0[k]
    for i in range(j):
        if i:
            weighted_rate(y, drag, scene, f, rate)
            for k in range(n2):
                weighted[k] = dt * rate[k]
        else:
            for k in range(n2):
                weighted[k] = dt * rate0[k]
        stage_solve(weighted, dt, storage, layout, pivots, scene, K, full, free, delta)
        if i == 0:
            for k in range(n2):
                first[k] = delta[k]
        elif i == 1 and check_stability:
            weight_into(first, mass, weighted)
            stage_solve(weighted, dt, storage, layout, pivots, scene, K, full, free, correction)
            size = 0.0
            corrected = 0.0
            for k in range(n2):
                size = max(size, abs(first[k]) / scale[k])
                corrected = max(corrected, abs(delta[k] - correction[k]) / scale[k])
            if size > 0.0 and corrected > size:
                return DIVERGED
        for k in range(n2):
            y[k] += delta[k]
    return OK


def extrapolate_row(previous, current, j):
    """Aitken-Neville in h: ``current[l] = current[l-1] + (current[l-1] - previous[l-1]) n_{j-l} / (n_j - n_{j-l})``
    for ``l = 1..j-1``; ``current[0]`` holds ``T_j1`` (harmonic sequence ``n_j = j``)."""
    n2 = current.shape[1]
    for column in range(1, j):
        lower = j - column
        for k in range(n2):
            current[column, k] = (current[column - 1, k]
                                  + (current[column - 1, k] - previous[column - 1, k]) * lower / (j - lower))



def extrapolation_piece(y, H, order, drag, scene, layout, K, D, storages, pivots, f, rate0, rate, previous, current,
                        delta, first, correction, weighted, full, free, scale):
    """One fixed-order macro step ``T_KK`` from ``y``, in place when it succeeds; returns a status.

    DIVERGED (``y`` untouched) when the stability check fails or the table's last
    correction exceeds the step's whole change, as the numpy version.
    """
    n2 = y.shape[0]
    n = n2 // 2
    weighted_rate(y, drag, scene, f, rate0)
    spring_blocks(y[:n], y[n:], scene, K, D)
    for k in range(n2):
        scale[k] = 1.0 + abs(y[k])
    for j in range(1, order + 1):
        status = extrapolation_row(j, y, rate0, H, drag, scene, layout, K, D, storages[j - 1], pivots[j - 1], f,
                                   rate, current[0], delta, first, correction, weighted, full, free, j == 2, scale)
        if status != OK:
            return status
        extrapolate_row(previous, current, j)
        previous, current = current, previous
    if order >= 2:
        size_correction = 0.0
        size_change = 0.0
        for k in range(n2):
            size_correction = max(size_correction, abs(previous[order - 1, k] - previous[order - 2, k]) / scale[k])
            size_change = max(size_change, abs(previous[order - 1, k] - y[k]) / scale[k])
        if not (math.isfinite(size_correction) and math.isfinite(size_change) and size_correction <= size_change):
            return DIVERGED
    for k in range(n2):
        y[k] = previous[order - 1, k]
    return OK


def extrapolation_fixed(y, steps, h, order, drag, scene, layout, max_halvings):
    """``steps`` fixed macro steps of ``h`` at ``order``, in place; returns ``(status, steps done, rejected)``.

    A diverging piece is replaced by its two halves, depth first (the numpy
    version's recursion, as a stack), at most ``max_halvings`` deep.
    """
    n2 = y.shape[0]
    n = n2 // 2
    springs, dim = scene[0].shape[0], scene[8]
    f = np.empty(n)
    K = np.empty((springs, dim, dim))
    D = np.empty((springs, dim, dim))
    storages = np.empty((order, layout[4]))
    pivots = np.empty((order, layout[1] + 2), dtype=np.int64)
    rate0, rate = np.empty(n2), np.empty(n2)
    previous, current = np.empty((order, n2)), np.empty((order, n2))
    delta, first, correction, weighted, scale = np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2)
    full, free = np.empty(n), np.empty(layout[1])
    sizes = np.empty(max_halvings + 2)
    depths = np.empty(max_halvings + 2, dtype=np.int64)
    rejected = 0
    for step in range(steps):
        top = 0
        sizes[0], depths[0] = h, 0
        while top >= 0:
            piece, depth = sizes[top], depths[top]
            status = extrapolation_piece(y, piece, order, drag, scene, layout, K, D, storages, pivots, f, rate0, rate,
                                         previous, current, delta, first, correction, weighted, full, free, scale)
            if status == OK:
                top -= 1
            elif status == DIVERGED and depth < max_halvings:
                rejected += 1
                sizes[top], depths[top] = 0.5 * piece, depth + 1  # the second half, run after the first
                top += 1
                sizes[top], depths[top] = 0.5 * piece, depth + 1
            else:
                return status, step, rejected
        if not finite(y):
            return NOT_FINITE, step, rejected
    return OK, steps, rejected


def scaled_error(error, y0, y1, tolerance):
    """:class:`integrator.control.ErrorNorm`: ``max |e| / (tol (1 + max(|y0|, |y1|)))``, inf when not finite."""
    value = 0.0
    for k in range(error.shape[0]):
        scale = tolerance * (1.0 + max(abs(y0[k]), abs(y1[k])))
        value = max(value, abs(error[k]) / scale)
        if not math.isfinite(y1[k]):
            return math.inf
    return value if math.isfinite(value) else math.inf


def extrapolation_work(column, jacobian_work, factorization_work, substep_work):
    total = jacobian_work
    for j in range(1, column + 1):
        total += factorization_work + j * substep_work
    return total


def extrapolation_adaptive(y, interval, h_max, first_step, previous_order, tolerance, drag, scene, layout,
                           max_order, first_column, min_step_fraction, max_trials, work):
    """Adaptive extrapolation over ``interval`` (SEULEX order and step control), in place.

    The kernel twin of :func:`integrator.advance.advance_adaptive` with
    :class:`~integrator.methods.extrapolation.ExtrapolatedEuler` and its
    controller, decision for decision. ``work`` = (Jacobian, factorization,
    substep) work. Returns ``(status, accepted, rejected, next step, next order)``.
    """
    n2 = y.shape[0]
    n = n2 // 2
    springs, dim = scene[0].shape[0], scene[8]
    rows = max_order
    f = np.empty(n)
    K = np.empty((springs, dim, dim))
    D = np.empty((springs, dim, dim))
    storages = np.empty((rows, layout[4]))
    pivots = np.empty((rows, layout[1] + 2), dtype=np.int64)
    rate0, rate = np.empty(n2), np.empty(n2)
    previous, current = np.empty((rows, n2)), np.empty((rows, n2))
    delta, first, correction, weighted, scale = np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2), np.empty(n2)
    estimate = np.empty(n2)
    full, free = np.empty(n), np.empty(layout[1])
    errors = np.empty(rows)
    steps = np.empty(rows + 1)
    per_time = np.empty(rows + 1)
    dt = min(first_step, h_max)
    proposal_order = previous_order
    elapsed = 0.0
    accepted = rejected = 0
    after_rejection = False
    while elapsed < interval:
        last, trial = trial_step(interval, elapsed, dt)
        target = first_column if proposal_order == 0 else proposal_order
        target = max(2, min(max_order, target))
        # -- the step: rows until convergence, as ExtrapolatedEuler._adaptive
        weighted_rate(y, drag, scene, f, rate0)
        spring_blocks(y[:n], y[n:], scene, K, D)
        for k in range(n2):
            scale[k] = 1.0 + abs(y[k])
        last_row = min(target + 1, max_order)
        count = 0          # estimates so far (columns 2..)
        column = 0         # accepted column, 0: rejected
        unstable = False
        singular = False
        err = math.inf
        for j in range(1, last_row + 1):
            status = extrapolation_row(j, y, rate0, trial, drag, scene, layout, K, D, storages[j - 1], pivots[j - 1],
                                       f, rate, current[0], delta, first, correction, weighted, full, free, j == 2,
                                       scale)
            if status == DIVERGED:
                unstable = True
                break
            if status != OK:
                singular = True
                break
            extrapolate_row(previous, current, j)
            previous, current = current, previous
            if j < 2:
                continue
            for k in range(n2):
                estimate[k] = previous[j - 1, k] - previous[j - 2, k]
            err = scaled_error(estimate, y, previous[j - 1], tolerance)
            errors[count] = err
            count += 1
            if j < target - 1:
                continue
            if err <= 1.0:
                column = j
                break
            if j == target - 1 and err > target * (target + 1):
                break
            if j == target and err > target + 1:
                break
        # -- the decision, as ExtrapolationController.decide
        if singular:
            accept = False
            next_step, next_order = trial * 0.2, proposal_order
        elif unstable or count == 0:
            accept = False
            next_step, next_order = 0.5 * trial, target
        else:
            for index in range(count):
                c = index + 2
                e = errors[index]
                if e == 0.0:
                    factor_ = 4.0
                elif not math.isfinite(e):
                    factor_ = 0.2
                else:
                    factor_ = min(4.0, max(0.2, 0.9 * e ** (-1.0 / c)))
                steps[c] = trial * factor_
                per_time[c] = extrapolation_work(c, work[0], work[1], work[2]) / steps[c]
            highest = count + 1
            accept = column > 0
            chosen = column if accept else min(target, highest)
            grow = False
            if chosen - 1 >= 2 and per_time[chosen - 1] < 0.8 * per_time[chosen]:
                chosen -= 1
            elif (accept and not after_rejection and chosen + 1 <= max_order
                  and (chosen - 1 < 2 or per_time[chosen] < 0.9 * per_time[chosen - 1])):
                grow = True
            if grow:
                next_step = (steps[chosen] * extrapolation_work(chosen + 1, work[0], work[1], work[2])
                             / extrapolation_work(chosen, work[0], work[1], work[2]))
                next_order = chosen + 1
            else:
                next_step = steps[chosen]
                if after_rejection or not accept:
                    next_step = min(next_step, trial)
                    chosen = min(chosen, target)
                next_order = max(2, chosen)
        # -- the driver, as advance_adaptive
        dt = next_step_size(accept, next_step, trial, dt, last, h_max)
        proposal_order = next_order
        if accept:
            for k in range(n2):
                y[k] = previous[column - 1, k]
            elapsed = interval if last else elapsed + trial
            accepted += 1
            after_rejection = False
        else:
            rejected += 1
            after_rejection = True
            if dt < min_step_fraction * interval:
                return STEP_TOO_SMALL, accepted, rejected, dt, proposal_order
        if accepted + rejected > max_trials:
            return TOO_MANY_STEPS, accepted, rejected, dt, proposal_order
    return OK, accepted, rejected, dt, proposal_order


# -- assembly of large scenes' Jacobians into CSR slots (the numpy path's helpers) ----------------
#
# The numpy kernel in integrator.forces builds (s, 3, 3) block arrays, four signed
# copies of them and a bincount over 36 s triplets: about 50 sparse matrix-vector
# products' worth of time per evaluation on a cloth. These make one pass over the
# springs and add each block's nine values into the CSR slots of the system's fixed
# pattern; the tests compare them with integrator.forces.spring_forces.

def assemble_springs(x, v, i, j, stiffness, rest_length, damping, definite, slots, force, dfdx, dfdv):
    """Add the springs' force and Jacobian values.

    Parameters
    ----------
    x, v : ndarray, shape (n, 3)
    i, j : ndarray of int, shape (s,)
    stiffness, rest_length, damping : ndarray, shape (s,)
    definite : bool
        Clamp compression and drop the damping's position derivative
        (see :func:`integrator.forces.spring_forces`).
    slots : ndarray of int, shape (s, 4, 9)
        CSR slot of each entry of the blocks (ii, ij, ji, jj), row-major.
    force : ndarray, shape (n, 3)
        Accumulated into.
    dfdx, dfdv : ndarray, shape (nnz,)
        Pattern values, accumulated into.
    """
    sign = (1.0, -1.0, -1.0, 1.0)
    for s in range(i.shape[0]):
        a, b = i[s], j[s]
        d0 = x[a, 0] - x[b, 0]
        d1 = x[a, 1] - x[b, 1]
        d2 = x[a, 2] - x[b, 2]
        length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        inverse = 1.0 / length if length > 0.0 else 0.0
        u0, u1, u2 = d0 * inverse, d1 * inverse, d2 * inverse
        ratio = rest_length[s] * inverse
        k, c = stiffness[s], damping[s]
        w0 = v[a, 0] - v[b, 0]
        w1 = v[a, 1] - v[b, 1]
        w2 = v[a, 2] - v[b, 2]
        closing = u0 * w0 + u1 * w1 + u2 * w2
        pull = k * (1.0 - ratio)
        f0 = -pull * d0 - c * closing * u0
        f1 = -pull * d1 - c * closing * u1
        f2 = -pull * d2 - c * closing * u2
        force[a, 0] += f0
        force[a, 1] += f1
        force[a, 2] += f2
        force[b, 0] -= f0
        force[b, 1] -= f1
        force[b, 2] -= f2

        u = (u0, u1, u2)
        pw = (w0 - closing * u0, w1 - closing * u1, w2 - closing * u2)
        jacobian_ratio = min(ratio, 1.0) if definite else ratio
        transverse = -k * (1.0 - jacobian_ratio)
        along = -k * jacobian_ratio
        damp_x = (not definite) and c != 0.0
        c_over_l = c * inverse
        for r in range(3):
            for q in range(3):
                value = along * u[r] * u[q]
                if r == q:
                    value += transverse
                if damp_x:
                    projector = (1.0 if r == q else 0.0) - u[r] * u[q]
                    value -= c_over_l * (closing * projector + u[r] * pw[q])
                entry = 3 * r + q
                for block in range(4):
                    dfdx[slots[s, block, entry]] += sign[block] * value
                if c != 0.0:
                    dv = -c * u[r] * u[q]
                    for block in range(4):
                        dfdv[slots[s, block, entry]] += sign[block] * dv


def free_system_values(mass, dfdx, dfdv, slots, h, has_dfdv):
    """Values of ``M - h df/dv - h^2 df/dx`` on the free-dof pattern, in one pass (``slots``: the full
    pattern's slot of each free entry, ``mass`` the mass matrix's values there)."""
    out = np.empty(slots.shape[0])
    h2 = h * h
    for k in range(slots.shape[0]):
        slot = slots[k]
        value = mass[k] - h2 * dfdx[slot]
        if has_dfdv:
            value -= h * dfdv[slot]
        out[k] = value
    return out


# -- explicit Runge-Kutta ----------------------------------------------------------------------

def unweighted_rate(y, drag, scene, f, rate):
    """``rate`` = ``(v, M^-1 f(x, v))`` at ``y``, pinned dofs at rest; ``f`` is work space (ndof)."""
    n = f.shape[0]
    mass, free_index = scene[4], scene[7]
    add_forces(y[:n], y[n:], drag, scene, f)
    for k in range(n):
        rate[k] = y[n + k]
        rate[n + k] = f[k] / mass[k] if free_index[k] >= 0 else 0.0


def first_same_as_last(a, b):
    """Whether the tableau's last stage is taken at the new point (its last row of ``a`` is ``b``, ``b_s = 0``)."""
    count = b.shape[0]
    if b[count - 1] != 0.0:
        return False
    for j in range(count - 1):
        if a[count - 1, j] != b[j]:
            return False
    return True


def next_first_stage(y, drag, scene, stages, f, fsal):
    """``stages[0] = f(y)`` at the accepted new point: the last stage itself when the tableau is FSAL.

    Its point was summed in the same order as ``y`` (``b_s = 0`` adds nothing),
    so it is bit for bit the same state, and one force evaluation per step is saved.
    """
    if fsal:
        last = stages.shape[0] - 1
        for k in range(y.shape[0]):
            stages[0, k] = stages[last, k]
    else:
        unweighted_rate(y, drag, scene, f, stages[0])


def explicit_rk_step(y, h, drag, scene, a, b, stages, f, point, y1):
    """One explicit Runge-Kutta step from ``y`` into ``y1``; ``stages[0]`` must hold ``f(y)``."""
    n2 = y.shape[0]
    count = b.shape[0]
    for i in range(1, count):
        for k in range(n2):
            total = 0.0
            for j in range(i):
                total += a[i, j] * stages[j, k]
            point[k] = y[k] + h * total
        unweighted_rate(point, drag, scene, f, stages[i])
    for k in range(n2):
        total = 0.0
        for i in range(count):
            total += b[i] * stages[i, k]
        y1[k] = y[k] + h * total


def explicit_rk_fixed(y, steps, h, drag, scene, a, b):
    """``steps`` explicit Runge-Kutta steps of ``h``, in place; returns ``(status, steps done)``."""
    n2 = y.shape[0]
    n = n2 // 2
    count = b.shape[0]
    stages = np.empty((count, n2))
    f = np.empty(n)
    point, y1 = np.empty(n2), np.empty(n2)
    fsal = first_same_as_last(a, b)
    unweighted_rate(y, drag, scene, f, stages[0])
    for step in range(steps):
        explicit_rk_step(y, h, drag, scene, a, b, stages, f, point, y1)
        for k in range(n2):
            y[k] = y1[k]
        if not finite(y):
            return NOT_FINITE, step
        next_first_stage(y, drag, scene, stages, f, fsal)
    return OK, steps


def explicit_rk_adaptive(y, interval, h_max, first_step, previous_error, tolerance, drag, scene, a, b, e,
                         error_order, min_step_fraction, max_trials):
    """Adaptive explicit Runge-Kutta over ``interval`` with PI control, in place (as ``rosenbrock_adaptive``).

    Returns ``(status, accepted, rejected, next step, last error)``.
    """
    n2 = y.shape[0]
    n = n2 // 2
    count = b.shape[0]
    stages = np.empty((count, n2))
    f = np.empty(n)
    point, y1, estimate = np.empty(n2), np.empty(n2), np.empty(n2)
    exponent = 1.0 / (error_order + 1)
    dt = min(first_step, h_max)
    memory = previous_error
    elapsed = 0.0
    accepted = rejected = 0
    after_rejection = False
    fsal = first_same_as_last(a, b)
    unweighted_rate(y, drag, scene, f, stages[0])
    while elapsed < interval:
        last, trial = trial_step(interval, elapsed, dt)
        explicit_rk_step(y, trial, drag, scene, a, b, stages, f, point, y1)
        for k in range(n2):
            total = 0.0
            for i in range(count):
                total += e[i] * stages[i, k]
            estimate[k] = trial * total
        accept, next_step, memory = pi_decision(scaled_error(estimate, y, y1, tolerance), trial, memory,
                                                after_rejection, exponent)
        dt = next_step_size(accept, next_step, trial, dt, last, h_max)
        if accept:
            for k in range(n2):
                y[k] = y1[k]
            elapsed = interval if last else elapsed + trial
            accepted += 1
            after_rejection = False
            next_first_stage(y, drag, scene, stages, f, fsal)
        else:
            rejected += 1
            after_rejection = True
            if dt < min_step_fraction * interval:
                return STEP_TOO_SMALL, accepted, rejected, dt, memory
        if accepted + rejected > max_trials:
            return TOO_MANY_STEPS, accepted, rejected, dt, memory
    return OK, accepted, rejected, dt, memory

"""LU factorizations of the implicit matrix in its storage (dense, band, block tridiagonal), and the
dispatch of a factorization and a solve on the layout's kind (CSR goes to :mod:`.cg`).

Partial pivoting everywhere but between the blocks of the block-tridiagonal LU, which falls back to
the pivoted band LU when a pivot block is nearly singular. A factorization returns :data:`OK` or
:data:`SINGULAR` (:data:`CG_FAILED` for a CSR matrix Jacobi cannot precondition).
"""

import math

import numpy as np

from .cg import jacobi_cg, jacobi_preconditioner
from .data import BANDED, BLOCK_TRIDIAGONAL, CSR, OK, SINGULAR


def band_factor(storage, n, kl, ku, pivots):
    """LU of a band matrix in LAPACK's factorization storage (as ``dgbtf2``); returns :data:`OK` or SINGULAR.

    ``A[r, c]`` is ``storage[c * ldab + kl + ku + r - c]``, ``ldab = 2 kl + ku + 1``;
    the first ``kl`` rows of each column take the fill-in of the row interchanges.

    Parameters
    ----------
    storage : ndarray, shape (n ldab,)
        The matrix, replaced by its factors.
    n, kl, ku : int
        Order, lower and upper bandwidth.
    pivots : ndarray of int64, shape (n + 1,)
        Written: the row interchanges, and last whether there were any (without, ``U``
        keeps the upper bandwidth ``ku``, and the solve skips the ``kl`` fill-in diagonals).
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
    """Solve with the factors of :func:`band_factor`, in place on ``b`` (shape (n,)).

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
    """LU with partial pivoting of a dense row-major matrix ``storage`` (shape (n^2,)), in place; OK or SINGULAR.

    ``pivots`` (int64, shape (n + 1,)) is written with the row interchanges.
    """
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
    """Solve with the factors of :func:`dense_factor`, in place on ``b`` (shape (n,))."""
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

    ``storage`` (shape (3 blocks dim^2,)): entry ``(r, c)`` of block ``(i, i-1)``, ``(i, i)``,
    ``(i, i+1)`` is at ``((i * 3 + w) * dim + r) * dim + c`` for ``w = 0, 1, 2``. Afterwards
    the sub-diagonal blocks hold ``L_i = A_{i,i-1} D_{i-1}^-1`` and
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
    """Solve with the factors of :func:`block_factor`, in place on ``b`` (shape (blocks dim,))."""
    if dim == 3:
        _block_solve3(storage, blocks, b)
        return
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



def _block_solve3(storage, blocks, b):
    """:func:`block_solve` of 3x3 blocks, unrolled, the last block row's unknowns held in locals (1.5x faster)."""
    p0, p1, p2 = b[0], b[1], b[2]
    for i in range(1, blocks):  # b_i -= L_i b_{i-1}
        s = i * 27
        q0 = b[3 * i] - (storage[s] * p0 + storage[s + 1] * p1 + storage[s + 2] * p2)
        q1 = b[3 * i + 1] - (storage[s + 3] * p0 + storage[s + 4] * p1 + storage[s + 5] * p2)
        q2 = b[3 * i + 2] - (storage[s + 6] * p0 + storage[s + 7] * p1 + storage[s + 8] * p2)
        b[3 * i], b[3 * i + 1], b[3 * i + 2] = q0, q1, q2
        p0, p1, p2 = q0, q1, q2
    n0 = n1 = n2 = 0.0
    for i in range(blocks - 1, -1, -1):  # b_i = D_i^-1 (b_i - U_i b_{i+1})
        t0, t1, t2 = b[3 * i], b[3 * i + 1], b[3 * i + 2]
        if i < blocks - 1:
            u = i * 27 + 18
            t0 -= storage[u] * n0 + storage[u + 1] * n1 + storage[u + 2] * n2
            t1 -= storage[u + 3] * n0 + storage[u + 4] * n1 + storage[u + 5] * n2
            t2 -= storage[u + 6] * n0 + storage[u + 7] * n1 + storage[u + 8] * n2
        d = i * 27 + 9
        n0 = storage[d] * t0 + storage[d + 1] * t1 + storage[d + 2] * t2
        n1 = storage[d + 3] * t0 + storage[d + 4] * t1 + storage[d + 5] * t2
        n2 = storage[d + 6] * t0 + storage[d + 7] * t1 + storage[d + 8] * t2
        b[3 * i], b[3 * i + 1], b[3 * i + 2] = n0, n1, n2


def factor(storage, layout, pivots, scene):
    """Factorize ``storage`` in place in its ``layout``; :data:`OK`, :data:`SINGULAR` or :data:`CG_FAILED`.

    Block-tridiagonal storage is ``[blocks | their copy | a band]``: when the
    block LU meets a nearly singular pivot block (possible with the exact
    Jacobian of compressed springs), the copy is laid out as a band and
    factorized with partial pivoting, and ``pivots[n + 1]`` says so.

    Parameters
    ----------
    storage : ndarray, shape (layout.size,)
    layout : MatrixLayout
    pivots : ndarray of int64, shape (layout.n_free + 2,)
    scene : KernelScene
        Its CSR pattern, for CG's preconditioner.
    """
    kind, n, kl, ku = layout.kind, layout.n_free, layout.lower, layout.upper
    if kind == BANDED:
        return band_factor(storage, n, kl, ku, pivots)
    if kind == CSR:
        return jacobi_preconditioner(storage, n, layout.values, scene)
    if kind == BLOCK_TRIDIAGONAL:
        values, dim = layout.values, layout.dim
        for k in range(values):
            storage[values + k] = storage[k]
        pivots[n + 1] = 0
        if block_factor(storage, n // dim, dim) == OK:
            return OK
        pivots[n + 1] = 1
        band = 2 * values
        copy_blocks_into_band(storage[values:band], n // dim, dim, kl, ku, storage[band:])
        return band_factor(storage[band:], n, kl, ku, pivots)
    return dense_factor(storage, n, pivots)


def copy_blocks_into_band(blocks, count, dim, kl, ku, band):
    """The three block diagonals of ``blocks`` (``count`` block rows) as a band matrix, for :func:`band_factor`.

    Parameters
    ----------
    blocks : ndarray, shape (3 count dim^2,)
        Block ``(i, i + w - 1)`` at ``(i * 3 + w) dim^2``, row-major.
    band : ndarray, shape ((2 kl + ku + 1) count dim,)
        Written (zeros outside the blocks).
    """
    ldab = 2 * kl + ku + 1
    size = dim * dim
    for k in range(band.shape[0]):
        band[k] = 0.0
    for i in range(count):
        for w in range(3):
            j = i + w - 1
            if j < 0 or j >= count:
                continue
            for r in range(dim):
                for c in range(dim):
                    row, column = i * dim + r, j * dim + c
                    band[column * ldab + kl + ku + row - column] = blocks[(i * 3 + w) * size + r * dim + c]


def substitute(storage, layout, pivots, scene, b, tau):
    """Solve with the factorization of :func:`factor` (of the matrix at ``tau``), in place on ``b`` (shape
    (n_free,)); OK, or CG_FAILED for CG."""
    kind, n, kl, ku = layout.kind, layout.n_free, layout.lower, layout.upper
    if kind == BANDED:
        band_solve(storage, n, kl, ku, pivots, b)
    elif kind == BLOCK_TRIDIAGONAL:
        if pivots[n + 1]:
            band_solve(storage[2 * layout.values:], n, kl, ku, pivots, b)
        else:
            block_solve(storage, n // layout.dim, layout.dim, b)
    elif kind == CSR:
        return jacobi_cg(storage, n, layout.values, scene, b, tau)
    else:
        dense_solve(storage, n, pivots, b)
    return OK

"""Forces, the springs' Jacobian blocks, ``df/dx`` products, and their assembly into matrix storage.

The compiled twin of :mod:`integrator.model.forces` and :mod:`integrator.model.assembly`, as plain loops. A
state is ``y = (x, v)``, flat, ``2 ndof``; a weighted rate ``W = (F_x, M F_v)`` as in the core
(:mod:`integrator.methods.core`).
"""

import math

import numpy as np

from .data import BLOCK_TRIDIAGONAL
from .guard import largest, spring_energy, spring_miss

#: The kernels whose ``prange`` loops run on all the process's threads (see :mod:`integrator.compiled`).
PARALLEL = ("free_system_values", "free_block_values", "spring_terms", "spring_energies", "linearization_misses")

#: numba's ``prange`` in the compiled copy of :data:`PARALLEL` (:mod:`integrator.compiled` sets it), else ``range``.
prange = range


def add_forces(x, v, drag, scene, f):
    """The total force at ``(x, v)``.

    Parameters
    ----------
    x, v : ndarray, shape (ndof,)
    drag : ndarray, shape (l dim,)
        The force on each of the scene's loaded particles (the handle, or the force ports).
    scene : KernelScene
    f : ndarray, shape (ndof,)
        Written.
    """
    if scene.dim == 3:  # (a constant: see spring_blocks)
        _add_forces(x, v, drag, scene, f, 3)
    else:
        _add_forces(x, v, drag, scene, f, scene.dim)


def _add_forces(x, v, drag, scene, f, dim):
    pairs, spring = scene.pairs, scene.spring
    lines, line_data = scene.line_particles, scene.line_data
    gravity, linear_damping = scene.gravity, scene.linear_damping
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
    loaded = scene.loaded
    for j in range(loaded.shape[0]):
        for r in range(dim):
            f[loaded[j] * dim + r] += drag[j * dim + r]


def spring_blocks(x, v, scene, K, D):
    """The springs' Jacobian blocks at ``(x, v)``: ``K[s] = df_i/dx_i``, ``D[s] = df_i/dv_i``.

    The blocks at (i, j) and (j, i) are ``-K[s]``, at (j, j) ``K[s]``. Exact,
    or with ``scene.definite`` the symmetric negative semi-definite approximation
    (compression clamped, the damping's position derivative dropped), as
    :func:`integrator.model.forces.spring_forces`.

    Parameters
    ----------
    x, v : ndarray, shape (ndof,)
    scene : KernelScene
    K, D : ndarray, shape (s, dim, dim)
        Written.
    """
    if scene.dim == 3:  # (a constant: the compiler unrolls the particle's loops)
        _spring_blocks(x, v, scene, K, D, 3)
    else:
        _spring_blocks(x, v, scene, K, D, scene.dim)


def _spring_blocks(x, v, scene, K, D, dim):
    pairs, spring, definite = scene.pairs, scene.spring, scene.definite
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
        ratio = rest * inverse
        jacobian_ratio = min(ratio, 1.0) if definite else ratio
        transverse = -stiffness * (1.0 - jacobian_ratio)
        along = -stiffness * jacobian_ratio
        # (the direction u = d / l and the transverse closing speed are recomputed where
        # used rather than kept in arrays: arrays made per call cost more than the springs)
        if damping == 0.0:
            for r in range(dim):
                for q in range(dim):
                    K[s, r, q] = ((x[a + r] - x[b + r]) * inverse) * ((x[a + q] - x[b + q]) * inverse) * along
                    D[s, r, q] = 0.0
                K[s, r, r] += transverse
            continue
        closing = 0.0
        for r in range(dim):
            closing += (x[a + r] - x[b + r]) * inverse * (v[a + r] - v[b + r])
        damp_x = not definite
        c_over_l = damping * inverse
        for r in range(dim):
            u_r = (x[a + r] - x[b + r]) * inverse
            for q in range(dim):
                u_q = (x[a + q] - x[b + q]) * inverse
                uu = u_r * u_q
                value = uu * along
                if r == q:
                    value += transverse
                if damp_x:
                    projector = (1.0 if r == q else 0.0) - uu
                    value -= c_over_l * (closing * projector + u_r * ((v[a + q] - v[b + q]) - closing * u_q))
                K[s, r, q] = value
                D[s, r, q] = -damping * uu


def dfdx_times(w, scene, K, out):
    """``out = df/dx @ w`` from the spring blocks ``K`` (shape (s, dim, dim)) and the penalty lines.

    Parameters
    ----------
    w, out : ndarray, shape (ndof,)
    """
    if scene.dim == 3:  # (a constant: see spring_blocks)
        _dfdx_times(w, scene, K, out, 3)
    else:
        _dfdx_times(w, scene, K, out, scene.dim)


def _dfdx_times(w, scene, K, out, dim):
    pairs = scene.pairs
    lines, line_data = scene.line_particles, scene.line_data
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
    """``storage`` = ``M - tau df/dv - tau^2 df/dx`` of the free dofs, in the scene's ``layout``.

    Parameters
    ----------
    K, D : ndarray, shape (s, dim, dim)
        The spring blocks of :func:`spring_blocks`.
    tau : float
    scene : KernelScene
    layout : MatrixLayout
    storage : ndarray, shape (layout.size,)
    """
    if scene.dim == 3:  # (a constant: see spring_blocks)
        _assemble(K, D, tau, scene, layout, storage, 3)
    else:
        _assemble(K, D, tau, scene, layout, storage, scene.dim)


def _assemble(K, D, tau, scene, layout, storage, dim):
    mass, linear_damping = scene.mass, scene.linear_damping
    slots, diagonal_slots = scene.spring_slots, scene.diagonal_slots
    lines, line_data, line_slots = scene.line_particles, scene.line_data, scene.line_slots
    # (block tridiagonal: not the fallback copy and band, which the factorization writes)
    used = layout.values if layout.kind == BLOCK_TRIDIAGONAL else layout.size
    for k in range(used):
        storage[k] = 0.0
    tau2 = tau * tau
    ndof = mass.shape[0]
    for k in range(ndof):
        slot = diagonal_slots[k]
        if slot >= 0:
            storage[slot] += mass[k] + tau * linear_damping
    for s in range(scene.pairs.shape[0]):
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


# -- rates of a state ------------------------------------------------------------------------------

def weighted_rate(y, drag, scene, f, rate):
    """``rate = (v, f(x, v))`` at ``y``.

    Parameters
    ----------
    y, rate : ndarray, shape (2 ndof,)
    f : ndarray, shape (ndof,)
        Work space.
    """
    n = f.shape[0]
    add_forces(y[:n], y[n:], drag, scene, f)
    for k in range(n):
        rate[k] = y[n + k]
        rate[n + k] = f[k]


def unweighted_rate(y, drag, scene, f, rate):
    """``rate = (v, M^-1 f(x, v))`` at ``y``, pinned dofs at rest (shapes as :func:`weighted_rate`)."""
    n = f.shape[0]
    mass, free_index = scene.mass, scene.free_index
    add_forces(y[:n], y[n:], drag, scene, f)
    for k in range(n):
        rate[k] = y[n + k]
        rate[n + k] = f[k] / mass[k] if free_index[k] >= 0 else 0.0


def add_multiple(factor, row, out):
    """``out += factor row`` (skipped for a zero factor, a tableau's common entry)."""
    if factor != 0.0:
        for k in range(out.shape[0]):
            out[k] += factor * row[k]


def weight_into(dy, mass, out):
    """``out = (dy_x, M dy_v)``: an increment in the weighted form of a rate.

    Parameters
    ----------
    dy, out : ndarray, shape (2 ndof,)
    mass : ndarray, shape (ndof,)
    """
    n = mass.shape[0]
    for k in range(n):
        out[k] = dy[k]
        out[n + k] = mass[k] * dy[n + k]


# -- assembly of large scenes' Jacobians into CSR slots (the numpy path's helpers) ----------------
#
# The numpy kernel in integrator.model.forces builds (s, 3, 3) block arrays, four signed
# copies of them and a bincount over 36 s triplets: about 50 sparse matrix-vector
# products' worth of time per evaluation on a cloth. These make one pass over the
# springs and add each block's nine values into the CSR slots of the system's fixed
# pattern; the tests compare them with integrator.model.forces.spring_forces.

def assemble_springs(x, v, i, j, stiffness, rest_length, damping, definite, slots, force, dfdx, dfdv):
    """Add the springs' force and Jacobian values.

    Parameters
    ----------
    x, v : ndarray, shape (n, 3)
    i, j : ndarray of int, shape (s,)
    stiffness, rest_length, damping : ndarray, shape (s,)
    definite : bool
        Clamp compression and drop the damping's position derivative
        (see :func:`integrator.model.forces.spring_forces`).
    slots : ndarray of int, shape (s, 4, 9)
        CSR slot of each entry of the blocks (ii, ij, ji, jj), row-major.
    force : ndarray, shape (n, 3)
        Accumulated into.
    dfdx, dfdv : ndarray, shape (nnz,)
        Pattern values, accumulated into.
    """
    sign = (1.0, -1.0, -1.0, 1.0)
    F, K, D = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    for s in range(i.shape[0]):
        a, b = i[s], j[s]
        _spring_term(x, v, a, b, stiffness[s], rest_length[s], damping[s], definite, F, K, D)
        for r in range(3):
            force[a, r] += F[r]
            force[b, r] -= F[r]
            for q in range(3):
                entry = 3 * r + q
                for block in range(4):
                    dfdx[slots[s, block, entry]] += sign[block] * K[r, q]
                if damping[s] != 0.0:
                    for block in range(4):
                        dfdv[slots[s, block, entry]] += sign[block] * D[r, q]


def spring_terms(x, v, i, j, stiffness, rest_length, damping, definite, ends_indptr, ends_spring, ends_sign, force,
                 F, K, D):
    """The springs' force, and each spring's force on its first particle ``F[s]`` and Jacobian blocks
    ``K[s] = df_i/dx_i``, ``D[s] = df_i/dv_i`` (the (i, j) and (j, i) blocks are their negatives, (j, j) they).

    The springs in parallel; then each particle's force gathered from its springs in parallel
    (``ends_spring[ends_indptr[p]:ends_indptr[p + 1]]``, with ``ends_sign`` +1 where the particle is the
    spring's first end, -1 where its second), in a fixed order. Other arguments as :func:`assemble_springs`;
    ``force`` (n, 3), ``F`` (s, 3), ``K, D`` (s, 3, 3) written."""
    for s in prange(i.shape[0]):
        _spring_term(x, v, i[s], j[s], stiffness[s], rest_length[s], damping[s], definite, F[s], K[s], D[s])
    for p in prange(force.shape[0]):
        f0 = f1 = f2 = 0.0
        for e in range(ends_indptr[p], ends_indptr[p + 1]):
            s = ends_spring[e]
            sign = ends_sign[e]
            f0 += sign * F[s, 0]
            f1 += sign * F[s, 1]
            f2 += sign * F[s, 2]
        force[p, 0] = f0
        force[p, 1] = f1
        force[p, 2] = f2


def _spring_term(x, v, a, b, k, rest, c, definite, F, K, D):
    """One spring from particle ``a`` to ``b``: its force on ``a`` into ``F`` (3), its blocks into ``K``, ``D``
    (3x3), written."""
    d0 = x[a, 0] - x[b, 0]
    d1 = x[a, 1] - x[b, 1]
    d2 = x[a, 2] - x[b, 2]
    length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    inverse = 1.0 / length if length > 0.0 else 0.0
    u0, u1, u2 = d0 * inverse, d1 * inverse, d2 * inverse
    ratio = rest * inverse
    w0 = v[a, 0] - v[b, 0]
    w1 = v[a, 1] - v[b, 1]
    w2 = v[a, 2] - v[b, 2]
    closing = u0 * w0 + u1 * w1 + u2 * w2
    pull = k * (1.0 - ratio)
    F[0] = -pull * d0 - c * closing * u0
    F[1] = -pull * d1 - c * closing * u1
    F[2] = -pull * d2 - c * closing * u2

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
            K[r, q] = value
            D[r, q] = -c * u[r] * u[q]


def scatter_spring_blocks(K, D, slots, damped, dfdx, dfdv):
    """The springs' blocks (:func:`spring_terms`) as values on the full pattern (what :func:`assemble_springs`
    adds), written: ``dfdx``, and ``dfdv`` where ``damped``.

    Parameters
    ----------
    K, D : ndarray, shape (s, 3, 3)
    slots : ndarray of int, shape (s, 4, 9)
    damped : bool
    dfdx, dfdv : ndarray, shape (nnz,)
    """
    sign = (1.0, -1.0, -1.0, 1.0)
    dfdx[:] = 0.0
    if damped:
        dfdv[:] = 0.0
    for s in range(K.shape[0]):
        for r in range(3):
            for q in range(3):
                entry = 3 * r + q
                for block in range(4):
                    dfdx[slots[s, block, entry]] += sign[block] * K[s, r, q]
                    if damped:
                        dfdv[slots[s, block, entry]] += sign[block] * D[s, r, q]


def spring_dfdx_times(K, i, j, u, out):
    """``out = df/dx @ u`` of the springs alone, from their blocks (:func:`spring_terms`), without a matrix.

    (Spring by spring, on one thread: gathered by particles on two, each spring's product taken at both
    ends, it took 7.6-11 ms at cloth:316 against 5.5 ms.)

    Parameters
    ----------
    K : ndarray, shape (s, 3, 3)
    i, j : ndarray of int, shape (s,)
    u, out : ndarray, shape (n, 3)
        ``out`` written.
    """
    out[:, :] = 0.0
    for s in range(i.shape[0]):
        a, b = i[s], j[s]
        for r in range(3):
            total = 0.0
            for q in range(3):
                total += K[s, r, q] * (u[a, q] - u[b, q])
            out[a, r] += total
            out[b, r] -= total


def free_block_values(K, D, damped, mass, h, indptr, diagonal, incidence_indptr, incidence_spring, incidence_block,
                      out):
    """``M - h df/dv - h^2 df/dx`` of the springs on the free particles' BSR layout, one block row per free
    particle, the rows in parallel: each row gathers its springs' blocks (a spring is read from both ends), so
    no two threads write one block and every thread count gives the same bits.

    Parameters
    ----------
    K, D : ndarray, shape (s, 3, 3)
        The springs' blocks (:func:`spring_terms`); ``D`` read only where ``damped``.
    damped : bool
    mass : ndarray, shape (rows, 3, 3)
        The mass matrix's diagonal blocks.
    h : float
    indptr : ndarray of int, shape (rows + 1,)
        The layout's block rows.
    diagonal : ndarray of int, shape (rows,)
        Each row's diagonal block.
    incidence_indptr, incidence_spring, incidence_block : ndarray of int
        Row ``a``'s springs, ``incidence_spring[incidence_indptr[a]:incidence_indptr[a + 1]]``, and the block of
        row ``a`` at each one's other end (-1: a pinned particle).
    out : ndarray, shape (nnzb, 3, 3)
        Written.
    """
    h2 = h * h
    for a in prange(indptr.size - 1):
        for k in range(indptr[a], indptr[a + 1]):
            for r in range(3):
                for q in range(3):
                    out[k, r, q] = 0.0
        own = diagonal[a]
        for r in range(3):
            for q in range(3):
                out[own, r, q] = mass[a, r, q]
        for e in range(incidence_indptr[a], incidence_indptr[a + 1]):
            s = incidence_spring[e]
            other = incidence_block[e]
            for r in range(3):
                for q in range(3):
                    value = h2 * K[s, r, q]
                    if damped:
                        value += h * D[s, r, q]
                    out[own, r, q] -= value
                    if other >= 0:
                        out[other, r, q] += value


def free_system_values(mass, dfdx, dfdv, slots, h, has_dfdv):
    """Values of ``M - h df/dv - h^2 df/dx`` on the free-dof pattern, in one pass.

    Parameters
    ----------
    mass : ndarray, shape (nnz_free,)
        The mass matrix's values on the free pattern.
    dfdx, dfdv : ndarray, shape (nnz,)
        Values on the full pattern.
    slots : ndarray of int, shape (nnz_free,)
        The full pattern's slot of each free entry (-1: an entry the pattern has not, zero: a block
        layout's, :class:`integrator.model.assembly.BlockLayout`).
    h : float
    has_dfdv : bool

    Returns
    -------
    ndarray, shape (nnz_free,)
    """
    out = np.empty(slots.shape[0])
    h2 = h * h
    for k in prange(slots.shape[0]):
        slot = slots[k]
        if slot < 0:
            out[k] = 0.0
            continue
        value = mass[k] - h2 * dfdx[slot]
        if has_dfdv:
            value -= h * dfdv[slot]
        out[k] = value
    return out


def spring_energies(x0, x1, i, j, stiffness, rest_length, chunks, energies):
    """The springs' elastic energy at ``x0`` and at ``x1`` (flat, 3-D), summed over the springs of each of ``chunks``
    (ascending spring bounds) in parallel: ``energies[c] = (at x0, at x1)`` for chunk ``c``, which the caller adds
    in order, so that the sum is the same at every thread count (the guard's energy balance of a large scene,
    :meth:`integrator.model.system.MassSpringSystem.energy_balance`; each spring's as the compiled guard's).
    """
    for chunk in prange(chunks.size - 1):
        before = after = 0.0
        for s in range(chunks[chunk], chunks[chunk + 1]):
            before += spring_energy(x0, 3 * i[s], 3 * j[s], 3, stiffness[s], rest_length[s])
            after += spring_energy(x1, 3 * i[s], 3 * j[s], 3, stiffness[s], rest_length[s])
        energies[chunk, 0] = before
        energies[chunk, 1] = after


def linearization_misses(x0, x1, i, j, stiffness, rest_length, chunks, misses):
    """Per chunk of springs, in parallel: ``misses[c] = (largest k |l1 - (l0 + u0 . dd)|, largest k |l0 - rest|)``,
    the tension a model linear in the step from ``x0`` to ``x1`` (flat, 3-D) misses and the tension at ``x0``
    (:meth:`integrator.model.system.MassSpringSystem.linearization_error` of a large scene; each spring's as the
    compiled guard's, :func:`integrator.kernels.guard.spring_miss`)."""
    for chunk in prange(chunks.size - 1):
        error = tension = 0.0
        for s in range(chunks[chunk], chunks[chunk + 1]):
            missed, held = spring_miss(x0, x1, 3 * i[s], 3 * j[s], 3, stiffness[s], rest_length[s])
            error, tension = largest(error, missed), largest(tension, held)
        misses[chunk, 0] = error
        misses[chunk, 1] = tension

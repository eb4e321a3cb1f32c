"""Compiled (numba) assembly of spring forces and Jacobians straight into CSR slots.

The numpy kernel in :mod:`integrator.forces` builds ``(s, 3, 3)`` block arrays,
four signed copies of them and a ``bincount`` over ``36 s`` triplets: about 50
sparse matrix-vector products' worth of time per evaluation on a cloth. This
kernel makes one pass over the springs and adds each block's nine values into
the CSR slots the system's fixed sparsity pattern assigned them, which is what
the implicit step needs and nothing more. Same mathematics as
:func:`integrator.forces.spring_forces` (the tests compare the two); used for
large scenes only, since the first call compiles (about a second).
"""

from __future__ import annotations

import numpy as np

_compiled_kernel = None


def assemble_springs(*args):
    """Add the springs' force and Jacobian values (see :func:`_assemble_springs`).

    numba is imported and the kernel compiled at the first call, not when this
    module is imported: this module is imported with the package (an FMU's
    bundled package must import all of its modules up front, since fmpy may
    delete the folder it was imported from), while only large scenes need
    numba.
    """
    global _compiled_kernel
    if _compiled_kernel is None:
        from numba import njit

        # No on-disk cache: it is keyed to this file's folder, which for an FMU is a
        # temporary one that fmpy may already have deleted ("no locator available").
        # Compiling once per process takes about a second.
        _compiled_kernel = njit(cache=False, nogil=True)(_assemble_springs)
    return _compiled_kernel(*args)


def _assemble_springs(x, v, i, j, stiffness, rest_length, damping, definite, slots, force, dfdx, dfdv):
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


_compiled_gather = None


def free_system_values(mass, dfdx, dfdv, slots, h, has_dfdv):
    """Values of ``M - h df/dv - h^2 df/dx`` on the free-dof pattern, in one pass.

    ``slots`` are the full-pattern slots of the free pattern's entries and
    ``mass`` the mass matrix's values there; the numpy version forms the full
    matrix's values and then gathers them, twice the memory traffic.
    """
    global _compiled_gather
    if _compiled_gather is None:
        from numba import njit

        _compiled_gather = njit(cache=False, nogil=True)(_free_system_values)
    return _compiled_gather(mass, dfdx, dfdv, slots, h, has_dfdv)


def _free_system_values(mass, dfdx, dfdv, slots, h, has_dfdv):
    out = np.empty(slots.shape[0])
    h2 = h * h
    for k in range(slots.shape[0]):
        slot = slots[k]
        value = mass[k] - h2 * dfdx[slot]
        if has_dfdv:
            value -= h * dfdv[slot]
        out[k] = value
    return out

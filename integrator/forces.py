"""Force kernels of mass-spring systems, each returning the force and both Jacobians.

Every kernel works on positions and velocities of shape ``(n, dim)`` and
returns a :class:`ForceTerms`: the force ``f`` (shape ``(n, dim)``) and the
Jacobians ``df/dx`` and ``df/dv`` as COO triplets over the flattened degrees
of freedom (``dof = particle * dim + axis``). Keeping a force and its
derivatives in one function is what keeps them consistent; the tests compare
each against finite differences.

All kernels are vectorised over springs/particles: no Python loop runs per
spring.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Triplets:
    """COO triplets ``(rows, cols, values)`` of a sparse Jacobian contribution."""

    rows: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    cols: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    values: np.ndarray = field(default_factory=lambda: np.empty(0))


@dataclass
class ForceTerms:
    """A force and its Jacobians.

    Attributes
    ----------
    force : ndarray, shape (n, dim)
    dfdx, dfdv : Triplets or None
        ``None`` means the Jacobian is identically zero (nothing to assemble).
    """

    force: np.ndarray
    dfdx: Triplets | None = None
    dfdv: Triplets | None = None


def _block_triplets(row_particles, col_particles, blocks, dim: int) -> Triplets:
    """Scatter ``dim x dim`` blocks at particle pairs into dof triplets.

    Parameters
    ----------
    row_particles, col_particles : ndarray of int, shape (b,)
    blocks : ndarray, shape (b, dim, dim)
    """
    axes = np.arange(dim)
    rows = (row_particles[:, None, None] * dim + axes[None, :, None]) + 0 * axes[None, None, :]
    cols = (col_particles[:, None, None] * dim + axes[None, None, :]) + 0 * axes[None, :, None]
    return Triplets(rows.ravel(), cols.ravel(), blocks.ravel())


def spring_forces(x, v, pairs, stiffness, rest_length, damping) -> ForceTerms:
    """Linear springs with damping along the spring.

    For a spring between particles ``i`` and ``j`` with ``d = x_i - x_j``,
    ``l = |d|``, ``u = d / l`` and ``w = v_i - v_j``, the force on ``i`` is::

        f_i = -k (l - L) u - c (u . w) u,      f_j = -f_i.

    Parameters
    ----------
    x, v : ndarray, shape (n, dim)
    pairs : ndarray of int, shape (s, 2)
    stiffness, rest_length, damping : ndarray, shape (s,)

    Notes
    -----
    ``df_i/dx_i = -k [(1 - L/l) I + (L/l) u u^T] - (c/l) [(u.w) P + u (P w)^T]``
    with ``P = I - u u^T``; ``df_i/dv_i = -c u u^T``; the blocks at ``(i, j)``
    and ``(j, i)`` are the negatives and ``(j, j)`` equals ``(i, i)``. The
    damping term's position derivative is kept (many codes drop it) so that the
    Jacobian is exact and Newton converges quadratically; it makes the
    Jacobian non-symmetric while the spring moves, which CG must be told of
    (see :mod:`integrator.linear_solvers`).

    A spring of zero length has no direction: it then pulls with ``-k d``
    (exact for zero rest length) and its damping is skipped.
    """
    n, dim = x.shape
    i, j = pairs[:, 0], pairs[:, 1]
    d = x[i] - x[j]
    length = np.linalg.norm(d, axis=1)
    has_length = length > 0
    safe_length = np.where(has_length, length, 1.0)
    u = d / safe_length[:, None] * has_length[:, None]
    w = v[i] - v[j]
    # (l - L) u = (1 - L/l) d, which stays finite at l -> 0.
    ratio = np.where(has_length, rest_length / safe_length, 0.0)
    closing_speed = np.einsum("sa,sa->s", u, w)
    f_i = -(stiffness * (1.0 - ratio))[:, None] * d - (damping * closing_speed)[:, None] * u

    force = np.zeros((n, dim))
    np.add.at(force, i, f_i)
    np.add.at(force, j, -f_i)

    eye = np.eye(dim)[None, :, :]
    uu = u[:, :, None] * u[:, None, :]
    projector = eye - uu
    k_block = -stiffness[:, None, None] * ((1.0 - ratio)[:, None, None] * eye + ratio[:, None, None] * uu)
    damping_over_length = np.where(has_length, damping / safe_length, 0.0)
    pw = np.einsum("sab,sb->sa", projector, w)
    k_block -= damping_over_length[:, None, None] * (
        closing_speed[:, None, None] * projector + u[:, :, None] * pw[:, None, :]
    )
    d_block = -damping[:, None, None] * uu

    def four_blocks(block):
        rows = np.concatenate([i, i, j, j])
        cols = np.concatenate([i, j, i, j])
        return _block_triplets(rows, cols, np.concatenate([block, -block, -block, block]), dim)

    has_damping = bool(np.any(damping != 0))
    return ForceTerms(force, four_blocks(k_block), four_blocks(d_block) if has_damping else None)


def penalty_line_forces(x, particles, points, directions, stiffness) -> ForceTerms:
    """Penalty forces pulling particles onto lines (the slides' ``[0, -k y]``).

    Particle ``p`` is pulled towards the line through ``a`` with unit direction
    ``e`` by ``f_p = -k (I - e e^T)(x_p - a)``; ``df_p/dx_p = -k (I - e e^T)``,
    a constant: the penalty is linear.

    Parameters
    ----------
    x : ndarray, shape (n, dim)
    particles : ndarray of int, shape (q,)
    points, directions : ndarray, shape (q, dim)  (directions of unit length)
    stiffness : ndarray, shape (q,)
    """
    n, dim = x.shape
    projector = np.eye(dim)[None, :, :] - directions[:, :, None] * directions[:, None, :]
    offset = x[particles] - points
    f_p = -stiffness[:, None] * np.einsum("qab,qb->qa", projector, offset)
    force = np.zeros((n, dim))
    np.add.at(force, particles, f_p)
    blocks = -stiffness[:, None, None] * projector
    return ForceTerms(force, _block_triplets(particles, particles, blocks, dim), None)


def viscous_forces(v, coefficient: float) -> ForceTerms:
    """Linear damping of every particle, ``f = -c v`` (``df/dv = -c I``).

    Parameters
    ----------
    v : ndarray, shape (n, dim)
    coefficient : float
        ``c``, in N s/m. Zero gives no Jacobian at all.
    """
    n, dim = v.shape
    if coefficient == 0:
        return ForceTerms(np.zeros((n, dim)))
    dofs = np.arange(n * dim)
    return ForceTerms(-coefficient * v, None, Triplets(dofs, dofs, np.full(n * dim, -coefficient)))


def gravity_forces(mass, gravity) -> ForceTerms:
    """Weight ``f = m g``, constant (no Jacobian).

    Parameters
    ----------
    mass : ndarray, shape (n,)
    gravity : ndarray, shape (dim,)
    """
    return ForceTerms(mass[:, None] * gravity[None, :])


def handle_forces(n: int, handle: int, drag) -> ForceTerms:
    """The external dragging force ``drag`` (shape ``(dim,)``) on particle ``handle``."""
    drag = np.asarray(drag, dtype=float)
    force = np.zeros((n, drag.shape[0]))
    force[handle] = drag
    return ForceTerms(force)

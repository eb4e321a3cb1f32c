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

from dataclasses import dataclass

import numpy as np


class Triplets:
    """COO triplets ``(rows, cols, values)`` of a sparse Jacobian contribution.

    Built from ``dim x dim`` blocks at particle pairs. The row and column
    indices depend only on the topology, so they are computed on first use
    only: a system with a fixed sparsity pattern reads them once, at set-up,
    and afterwards uses nothing but ``values``.
    """

    def __init__(self, row_particles: np.ndarray, col_particles: np.ndarray, blocks: np.ndarray):
        self.row_particles, self.col_particles = row_particles, col_particles
        self.dim = blocks.shape[-1]
        self.values = blocks.reshape(-1)

    @property
    def rows(self) -> np.ndarray:
        axes = np.arange(self.dim)
        return np.broadcast_to(self.row_particles[:, None, None] * self.dim + axes[None, :, None],
                               (self.row_particles.size, self.dim, self.dim)).ravel()

    @property
    def cols(self) -> np.ndarray:
        axes = np.arange(self.dim)
        return np.broadcast_to(self.col_particles[:, None, None] * self.dim + axes[None, None, :],
                               (self.col_particles.size, self.dim, self.dim)).ravel()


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


def _accumulate(n: int, dim: int, particles: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-particle sums of ``values`` (shape ``(len(particles), dim)``): ``np.add.at``, but fast."""
    flat = (particles[:, None] * dim + np.arange(dim)[None, :]).ravel()
    return np.bincount(flat, weights=values.ravel(), minlength=n * dim).reshape(n, dim)


def spring_forces(x, v, pairs, stiffness, rest_length, damping, *, definite: bool = False) -> ForceTerms:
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

    ``definite=True`` returns a negative semi-definite, symmetric
    approximation of ``df/dx`` instead of the exact one (the force is
    unchanged): a compressed spring's transverse term ``(1 - L/l) < 0`` is
    clamped to 0 (Choi and Ko, SIGGRAPH 2002) and the damping force's position
    derivative is dropped (as Baraff and Witkin do). The implicit system
    matrix ``M - h df/dv - h^2 df/dx`` is then symmetric positive definite,
    which conjugate gradients need; the step stays first order and stable,
    but is no longer exactly the linearized implicit Euler step.
    """
    n, dim = x.shape
    i, j = pairs[:, 0], pairs[:, 1]
    d = x[i] - x[j]
    length = np.sqrt((d * d).sum(axis=1))
    has_length = length > 0
    inverse_length = np.divide(1.0, length, out=np.zeros_like(length), where=has_length)
    u = d * inverse_length[:, None]
    # (l - L) u = (1 - L/l) d, which stays finite at l -> 0.
    ratio = rest_length * inverse_length
    has_damping = bool(np.any(damping != 0))
    if has_damping:
        w = v[i] - v[j]
        closing_speed = (u * w).sum(axis=1)
        f_i = -(stiffness * (1.0 - ratio))[:, None] * d - (damping * closing_speed)[:, None] * u
    else:
        f_i = -(stiffness * (1.0 - ratio))[:, None] * d
    force = _accumulate(n, dim, np.concatenate([i, j]), np.concatenate([f_i, -f_i]))

    uu = u[:, :, None] * u[:, None, :]
    jacobian_ratio = np.minimum(ratio, 1.0) if definite else ratio
    # -k [(1 - L/l) I + (L/l) u u^T], built in place on the u u^T array
    k_block = uu * (-stiffness * jacobian_ratio)[:, None, None]
    diagonal = k_block.reshape(-1, dim * dim)[:, :: dim + 1]
    diagonal -= (stiffness * (1.0 - jacobian_ratio))[:, None]
    if has_damping and not definite:
        # -(c/l) [(u.w) P + u (P w)^T],  P = I - u u^T,  P w = w - (u.w) u
        c_over_l = damping * inverse_length
        pw = w - closing_speed[:, None] * u
        k_block -= (c_over_l * closing_speed)[:, None, None] * -uu
        k_block.reshape(-1, dim * dim)[:, :: dim + 1] -= (c_over_l * closing_speed)[:, None]
        k_block -= c_over_l[:, None, None] * (u[:, :, None] * pw[:, None, :])
    if has_damping:
        d_block = uu * -damping[:, None, None]

    rows = np.concatenate([i, i, j, j])
    cols = np.concatenate([i, j, i, j])

    def four_blocks(block):
        return Triplets(rows, cols, np.concatenate([block, -block, -block, block]))

    return ForceTerms(force, four_blocks(k_block), four_blocks(d_block) if has_damping else None)


def spring_scatter(pairs: np.ndarray, dim: int) -> np.ndarray:
    """Where :func:`spring_force` adds each spring end's force components: flat dofs, shape (2 s dim,)."""
    ends = np.concatenate([pairs[:, 0], pairs[:, 1]])
    return (ends[:, None] * dim + np.arange(dim)[None, :]).ravel()


def spring_force(x, v, pairs, stiffness, rest_length, damping, *, scatter=None, damped=None) -> np.ndarray:
    """The force of :func:`spring_forces` alone, flat, shape (n dim,): what the stages between Jacobians need.

    Same formula, without the ``(s, dim, dim)`` Jacobian blocks. ``scatter``
    (:func:`spring_scatter`) and ``damped`` (any nonzero damping) depend only
    on the scene; a caller that steps often passes them precomputed.
    """
    n, dim = x.shape
    if scatter is None:
        scatter = spring_scatter(pairs, dim)
    if damped is None:
        damped = bool(np.any(damping != 0))
    i, j = pairs[:, 0], pairs[:, 1]
    d = x[i] - x[j]
    length = np.sqrt((d * d).sum(axis=1))
    if length.size and length.min() > 0:
        inverse_length = 1.0 / length
    else:  # a spring of zero length pulls with -k d (exact for zero rest length), no damping
        inverse_length = np.divide(1.0, length, out=np.zeros_like(length), where=length > 0)
    scale = stiffness * (1.0 - rest_length * inverse_length)
    if damped:
        w = v[i] - v[j]
        # -c (u.w) u = -(c (d.w) / l^2) d
        scale = scale + damping * (d * w).sum(axis=1) * (inverse_length * inverse_length)
    f_i = scale[:, None] * d
    return np.bincount(scatter, weights=np.concatenate([-f_i, f_i]).ravel(), minlength=n * dim)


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
    force = _accumulate(n, dim, particles, f_p)
    blocks = -stiffness[:, None, None] * projector
    return ForceTerms(force, Triplets(particles, particles, blocks), None)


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
    # 1 x 1 blocks on the dofs: the diagonal only
    return ForceTerms(-coefficient * v, None, Triplets(dofs, dofs, np.full((n * dim, 1, 1), -coefficient)))


def gravity_forces(mass, gravity) -> ForceTerms:
    """Weight ``f = m g``, constant (no Jacobian).

    Parameters
    ----------
    mass : ndarray, shape (n,)
    gravity : ndarray, shape (dim,)
    """
    return ForceTerms(mass[:, None] * gravity[None, :])


def handle_forces(n: int, loaded, drag) -> ForceTerms:
    """The external forces ``drag`` (shape ``(len(loaded), dim)``, or ``(dim,)`` for one particle) on the
    particles ``loaded`` (the handle, or the force ports)."""
    loaded = np.atleast_1d(np.asarray(loaded, dtype=np.int64))
    drag = np.asarray(drag, dtype=float).reshape(loaded.size, -1)
    force = np.zeros((n, drag.shape[1]))
    force[loaded] = drag
    return ForceTerms(force)

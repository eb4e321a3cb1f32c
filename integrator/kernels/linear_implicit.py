"""The core of every implicit kernel: a linearization (the spring blocks, the implicit matrix
factorized) and its stage solves ``(I - tau J) K = F``.

The compiled twin of :mod:`integrator.methods.core`. The matrix of the free dofs is
``M - tau df/dv - tau^2 df/dx`` in the scene's :class:`MatrixLayout`, assembled from the spring
blocks (:func:`.forces.assemble`) and factorized (:func:`.factorizations.factor`) by the method
kernels themselves; the extrapolation keeps one factorization per row of its table, the other
methods one. (Not through a helper here: numba optimizes each compiled function together with
everything it calls, so every function between a driver and the factorizations compiles them once
more, seconds each.)
"""

import math
from typing import NamedTuple

import numpy as np

from .data import CG_FAILURES, OK
from .factorizations import substitute
from .forces import dfdx_times


class Linearization(NamedTuple):
    """Work space of a linearized step (``rows`` factorizations, each of its own ``tau``).

    Attributes
    ----------
    f : ndarray, shape (ndof,)
        Forces.
    K, D : ndarray, shape (s, dim, dim)
        The spring blocks at the step's start.
    storage : ndarray, shape (rows, layout.size)
        The implicit matrices, factorized.
    pivots : ndarray of int64, shape (rows, n_free + 2)
    full : ndarray, shape (ndof,)
    free : ndarray, shape (n_free,)
        A solve's right-hand side and solution.
    """

    f: np.ndarray
    K: np.ndarray
    D: np.ndarray
    storage: np.ndarray
    pivots: np.ndarray
    full: np.ndarray
    free: np.ndarray


def linearization(ndof, scene, layout, rows):
    """The work space of a linearized step of ``scene`` with ``rows`` factorizations."""
    springs, dim = scene.pairs.shape[0], scene.dim
    return Linearization(np.empty(ndof), np.empty((springs, dim, dim)), np.empty((springs, dim, dim)),
                         np.empty((rows, layout.size)), np.empty((rows, layout.n_free + 2), dtype=np.int64),
                         np.empty(ndof), np.empty(layout.n_free))


def stage_solve(W, tau, storage, pivots, scene, layout, linear, out):
    """``out = K`` with ``(I - tau J) K = F`` for the weighted ``W``; returns whether anything was solved.

    ``K_v`` from ``(M - tau df/dv - tau^2 df/dx) K_v = W_v + tau df/dx W_x`` on the
    free dofs (zero on pinned ones), ``K_x = W_x + tau K_v``. An exactly zero
    right-hand side (at rest in equilibrium) solves nothing.

    Parameters
    ----------
    W, out : ndarray, shape (2 ndof,)
    tau : float
    storage, pivots : ndarray
        The factorization of ``tau``'s matrix: a row of ``linear.storage`` and ``linear.pivots``.
    scene : KernelScene
    layout : MatrixLayout
    linear : Linearization
        The spring blocks, and the solve's vectors.
    """
    free_index, full, free = scene.free_index, linear.full, linear.free
    n = full.shape[0]
    dfdx_times(W[:n], scene, linear.K, full)
    nonzero = False
    for k in range(n):
        i = free_index[k]
        if i >= 0:
            value = W[n + k] + tau * full[k]
            free[i] = value
            if value != 0.0:
                nonzero = True
    if nonzero and substitute(storage, layout, pivots, scene, free, tau) != OK:
        # CG failed: say so in the counters and poison the stage, so that a fixed step
        # fails (the Python side then takes the numpy path, which falls back to SuperLU)
        # and an adaptive one is rejected and retried smaller
        scene.counters[CG_FAILURES] += 1
        for i in range(free.shape[0]):
            free[i] = math.nan
    for k in range(n):
        i = free_index[k]
        kv = free[i] if (i >= 0 and nonzero) else 0.0
        out[n + k] = kv
        out[k] = W[k] + tau * kv
    return nonzero

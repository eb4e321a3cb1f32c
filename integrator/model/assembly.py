"""CSR assembly of the force Jacobians on a pattern fixed by the topology.

:class:`SparsityPattern` is the CSR structure shared by ``df/dx``, ``df/dv``
and the implicit system matrix, computed once per system; the force kernels'
COO triplets are scattered into its slots (:func:`triplet_slots`,
:func:`summed_values`), so a step's matrices are one ``bincount`` each.
:class:`ForceEvaluation` is one state's force and Jacobian values on it.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..compiled import csr_product, scatter_spring_blocks, spring_dfdx_times


#: The pattern size from which :meth:`SparsityPattern.times` runs compiled (below, numpy's few calls cost less
#: than a compiled call's threads; the multigrid's scenes are far above).
COMPILED_PRODUCT_MIN_NNZ = 100_000


class ForceEvaluation:
    """``f`` (shape ``(ndof,)``) and the Jacobians ``df/dx``, ``df/dv`` at one state.

    The Jacobians are held as their values on the system's fixed sparsity
    pattern (:class:`SparsityPattern`; ``None``: identically zero), from which
    the implicit system matrix is formed without sparse arithmetic and
    products are taken without building a matrix object; ``dfdx`` and
    ``dfdv`` build the scipy matrices on first use.

    Or, where the springs are the only forces with a Jacobian, as the springs' own blocks
    (``springs``, :class:`SpringBlocks`): the multigrid's BSR matrix is gathered from them and
    ``df/dx u`` taken spring by spring; the pattern's values are scattered from them only when
    something asks for them (:attr:`dfdx_values`).
    """

    __slots__ = ("f", "_dfdx_values", "_dfdv_values", "pattern", "springs", "_dfdx", "_dfdv")

    def __init__(self, f: np.ndarray, pattern: "SparsityPattern", dfdx_values, dfdv_values,
                 springs: "SpringBlocks | None" = None):
        self.f, self.pattern, self.springs = f, pattern, springs
        self._dfdx_values, self._dfdv_values = dfdx_values, dfdv_values
        self._dfdx = self._dfdv = None

    def _scatter_springs(self) -> None:
        """The pattern's values from the springs' blocks, both at once, at the first ask."""
        if self._dfdx_values is None and self.springs is not None:
            self._dfdx_values, self._dfdv_values = self.springs.pattern_values(self.pattern)

    @property
    def dfdx_values(self) -> np.ndarray | None:
        self._scatter_springs()
        return self._dfdx_values

    @property
    def dfdv_values(self) -> np.ndarray | None:
        self._scatter_springs()
        return self._dfdv_values

    @property
    def dfdx(self) -> sp.csr_matrix:
        if self._dfdx is None:
            self._dfdx = self.pattern.matrix(self.dfdx_values)
        return self._dfdx

    @property
    def dfdv(self) -> sp.csr_matrix:
        if self._dfdv is None:
            self._dfdv = self.pattern.matrix(self.dfdv_values)
        return self._dfdv

    def dfdx_times(self, u: np.ndarray) -> np.ndarray:
        """``df/dx @ u``, shape (ndof,)."""
        if self.springs is not None:
            return self.springs.dfdx_times(u)
        if self.dfdx_values is None:
            return np.zeros_like(u)
        return self.pattern.times(self.dfdx_values, u)


class SpringBlocks:
    """The springs' Jacobian blocks at one state, ``K[s] = df_i/dx_i`` and ``D[s] = df_i/dv_i`` (shape (s, 3, 3); the
    (i, j) and (j, i) blocks are their negatives, (j, j) they), of a 3-D scene whose springs are its only forces
    with a Jacobian (:meth:`integrator.model.system.MassSpringSystem.evaluate`, compiled).

    ``ends``: the springs' particles (:class:`integrator.model.system.SpringEnds`); ``slots`` (shape (s, 4, 9)): each block entry's slot of the
    full pattern (ii, ij, ji, jj), to scatter the pattern's values when something asks for them; ``damped``: some
    spring has damping (else ``df/dv`` is zero).
    """

    __slots__ = ("K", "D", "ends", "slots", "damped")

    def __init__(self, K: np.ndarray, D: np.ndarray, ends, slots: np.ndarray, damped: bool):
        self.K, self.D, self.ends, self.slots, self.damped = K, D, ends, slots, damped

    def pattern_values(self, pattern: "SparsityPattern") -> tuple:
        """``(dfdx, dfdv)`` values on ``pattern`` (``dfdv`` None where no spring is damped)."""
        dfdx = np.empty(pattern.nnz)
        dfdv = np.empty(pattern.nnz if self.damped else 1)
        scatter_spring_blocks(self.K, self.D, self.slots, self.damped, dfdx, dfdv)
        return dfdx, dfdv if self.damped else None

    def dfdx_times(self, u: np.ndarray) -> np.ndarray:
        """``df/dx @ u`` spring by spring (compiled), shape (ndof,)."""
        out = np.empty(u.size)
        ends = self.ends
        spring_dfdx_times(self.K, ends.first, ends.second, np.ascontiguousarray(u, dtype=float).reshape(-1, 3),
                          out.reshape(-1, 3))
        return out


class SparsityPattern:
    """The CSR structure shared by ``df/dx``, ``df/dv`` and the implicit system matrix.

    Fixed by the topology (springs, penalty lines, damping), it is computed
    once: every COO triplet the force kernels emit gets the index of its CSR
    slot (``scatter``), so assembling a step's matrices is one ``bincount``
    per matrix, with no COO-to-CSR conversion. The pattern includes the
    diagonal (for the mass matrix) and a restriction to the free dofs.
    """

    def __init__(self, ndof: int, rows: np.ndarray, cols: np.ndarray, free_dofs: np.ndarray):
        diagonal = np.arange(ndof)
        keys = np.unique(np.concatenate([rows * ndof + cols, diagonal * ndof + diagonal]))
        self.ndof = ndof
        self.nnz = keys.size
        pattern_rows, self.indices = np.divmod(keys, ndof)
        self.indptr = np.searchsorted(pattern_rows, np.arange(ndof + 1))
        self._keys = keys
        self.diagonal = np.searchsorted(keys, diagonal * ndof + diagonal)
        # restriction to the free dofs: which slots survive, and their new CSR structure
        is_free = np.zeros(ndof, dtype=bool)
        is_free[free_dofs] = True
        new_index = np.full(ndof, -1)
        new_index[free_dofs] = np.arange(free_dofs.size)
        self.free_slots = np.flatnonzero(is_free[pattern_rows] & is_free[self.indices])
        free_rows = new_index[pattern_rows[self.free_slots]]
        self.free_indices = new_index[self.indices[self.free_slots]]
        self.free_indptr = np.searchsorted(free_rows, np.arange(free_dofs.size + 1))
        self.n_free = free_dofs.size
        # scipy keeps CSR indices as int32 when they fit; handing it int64 arrays
        # makes it convert (copy) them for every matrix built on the pattern.
        if self.nnz < np.iinfo(np.int32).max:
            self.indices, self.indptr = self.indices.astype(np.int32), self.indptr.astype(np.int32)
            self.free_indices, self.free_indptr = self.free_indices.astype(np.int32), self.free_indptr.astype(np.int32)

    def scatter(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """CSR slot of each ``(row, col)`` triplet (all must lie in the pattern)."""
        return np.searchsorted(self._keys, rows * self.ndof + cols)

    def matrix(self, values: np.ndarray | None) -> sp.csr_matrix:
        """The matrix with these values (``None``: the zero matrix, which stores nothing)."""
        if values is None:
            return sp.csr_matrix((self.ndof, self.ndof))
        return sp.csr_matrix((values, self.indices, self.indptr), shape=(self.ndof, self.ndof))

    def times(self, values: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``A @ u`` for the matrix with these values, without building it (every row stores its diagonal).

        On a large pattern compiled, on all threads: numpy's gather and ``reduceat`` cost about 5 products of
        scipy's (44 ms at cloth:316, once per linearized step)."""
        if self.nnz >= COMPILED_PRODUCT_MIN_NNZ:
            out = np.empty(self.ndof)
            csr_product(self.indptr, self.indices, np.ascontiguousarray(values, dtype=float),
                        np.ascontiguousarray(u, dtype=float), out)
            return out
        return np.add.reduceat(values * u[self.indices], self.indptr[:-1])

    def free_times(self, free_values: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The same on the free-dof pattern, for values of :meth:`free_matrix`'s layout."""
        return np.add.reduceat(free_values * u[self.free_indices], self.free_indptr[:-1])

    def free_matrix(self, values: np.ndarray) -> sp.csr_matrix:
        """The matrix with these full-pattern values, restricted to the free dofs."""
        return sp.csr_matrix((values[self.free_slots], self.free_indices, self.free_indptr),
                             shape=(self.n_free, self.n_free))


class BlockLayout:
    """The free pattern of a 3-D scene as a BSR structure of 3x3 blocks, one block row per free particle.

    The multigrid works on 3x3 blocks (a particle's), and scipy's conversion of each step's CSR
    matrix to BSR cost about 8 products of it (``cloth:100``, ``cloth:316``); the system values are
    written in this layout instead (``slots``: each BSR entry's slot of the full pattern, -1 where the
    CSR pattern has none, a zero of a block only partly stored), and a BSR product costs what a CSR
    one does (0.83-1.2x). ``mass``: the mass matrix's values in this layout.
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, slots: np.ndarray, diagonal: tuple, n_free: int):
        self.indptr, self.indices, self.slots, self.n_free = indptr, indices, slots, n_free
        self._diagonal = diagonal  # (the diagonal's entries in the free CSR pattern, and here)

    @classmethod
    def of(cls, pattern: SparsityPattern, free_dofs: np.ndarray) -> "BlockLayout | None":
        particles = free_dofs.reshape(-1, 3) if free_dofs.size % 3 == 0 else None
        if particles is None or not (np.all(particles[:, 0] % 3 == 0)
                                     and np.all(particles == particles[:, :1] + np.arange(3))):
            return None
        rows = np.repeat(np.arange(pattern.n_free), np.diff(pattern.free_indptr))
        cols = pattern.free_indices.astype(np.int64)
        blocks = particles.shape[0]
        keys, block_of_entry = np.unique((rows // 3) * blocks + cols // 3, return_inverse=True)
        indptr = np.searchsorted(keys // blocks, np.arange(blocks + 1)).astype(np.int32)
        indices = (keys % blocks).astype(np.int32)
        position = block_of_entry * 9 + (rows % 3) * 3 + cols % 3
        slots = np.full(keys.size * 9, -1, dtype=np.int64)
        slots[position] = pattern.free_slots
        on_diagonal = np.flatnonzero(rows == cols)
        return cls(indptr, indices, slots, (on_diagonal, position[on_diagonal]), pattern.n_free)

    def mass(self, free_mass_values: np.ndarray) -> np.ndarray:
        """The mass matrix's values here (``free_mass_values``: on the free CSR pattern, zero off its diagonal)."""
        in_csr, here = self._diagonal
        values = np.zeros(self.slots.size)
        values[here] = free_mass_values[in_csr]
        return values

    def matrix(self, values: np.ndarray) -> sp.bsr_matrix:
        """The BSR matrix with these values (shape ``(9 nnzb,)``, this layout's order)."""
        return sp.bsr_matrix((values.reshape(-1, 3, 3), self.indices, self.indptr), shape=(self.n_free, self.n_free))


def pattern_of(ndof: int, parts, free_dofs: np.ndarray) -> SparsityPattern:
    """The pattern holding every triplet of ``parts`` (the kernels' Jacobian triplets), plus the diagonal.

    Parameters
    ----------
    ndof : int
        Degrees of freedom.
    parts : list of forces.Triplets
        Each with ``rows`` and ``cols``, int arrays of equal length.
    free_dofs : ndarray of int, shape (n_free,)
        The dofs the implicit systems keep.
    """
    empty = [np.empty(0, dtype=np.int64)]
    rows = np.concatenate([p.rows for p in parts] or empty)
    cols = np.concatenate([p.cols for p in parts] or empty)
    return SparsityPattern(ndof, rows, cols, free_dofs)


def triplet_slots(pattern: SparsityPattern, parts) -> np.ndarray | None:
    """The CSR slot of every triplet of ``parts``, in order (``None`` without parts: that Jacobian is zero)."""
    if not parts:
        return None
    return pattern.scatter(np.concatenate([p.rows for p in parts]), np.concatenate([p.cols for p in parts]))


def summed_values(pattern: SparsityPattern, slots: np.ndarray | None, parts) -> np.ndarray | None:
    """The triplet values of ``parts`` summed into their ``slots`` (from :func:`triplet_slots`), shape (nnz,).

    Duplicates add up: the kernels' blocks overlap where springs share a
    particle. ``None`` when no force has this Jacobian (no damping: no
    damping Jacobian).
    """
    if slots is None:
        return None
    values = np.concatenate([p.values for p in parts])
    return np.bincount(slots, weights=values, minlength=pattern.nnz)

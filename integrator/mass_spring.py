"""Second-order mass-spring systems ``M x'' = f(x, v)``.

Three things are kept apart:

* :class:`Scene` -- immutable configuration: particles (mass, pinned), springs,
  penalty lines, gravity, linear damping and the handle particle;
* :class:`SecondOrderState` -- positions and velocities, flattened to degrees
  of freedom (``dof = particle * dim + axis``);
* :class:`MassSpringSystem` -- a scene plus the data derived from it once
  (mass per dof, free dofs), and :meth:`MassSpringSystem.bind` to hold an input
  (the dragging force) fixed over a step.

Pinned particles are eliminated from the implicit systems (their rows and
columns are dropped) rather than held by stiff springs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import forces as F
from .compiled import assemble_springs, free_system_values


def _as_float_array(value, shape, name: str) -> np.ndarray:
    array = np.broadcast_to(np.asarray(value, dtype=float), shape).copy()
    if not np.all(np.isfinite(array)):
        raise ValueError(f"`{name}` must be finite, got {value!r}.")
    return array


@dataclass(frozen=True)
class Springs:
    """Springs between particle pairs.

    Attributes
    ----------
    pairs : ndarray of int, shape (s, 2)
    stiffness, rest_length, damping : ndarray, shape (s,)
        N/m, m, N s/m.
    """

    pairs: np.ndarray
    stiffness: np.ndarray
    rest_length: np.ndarray
    damping: np.ndarray

    @classmethod
    def create(cls, pairs, stiffness, rest_length, damping=0.0) -> "Springs":
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        s = pairs.shape[0]
        springs = cls(
            pairs,
            _as_float_array(stiffness, (s,), "stiffness"),
            _as_float_array(rest_length, (s,), "rest_length"),
            _as_float_array(damping, (s,), "damping"),
        )
        for name in ("stiffness", "rest_length", "damping"):
            if np.any(getattr(springs, name) < 0):
                raise ValueError(f"spring `{name}` must be non-negative, got {getattr(springs, name).min()!r}.")
        return springs


@dataclass(frozen=True)
class PenaltyLines:
    """Penalty forces pulling particles onto lines (see :func:`forces.penalty_line_forces`)."""

    particles: np.ndarray
    points: np.ndarray
    directions: np.ndarray
    stiffness: np.ndarray

    @classmethod
    def create(cls, particles, points, directions, stiffness) -> "PenaltyLines":
        particles = np.atleast_1d(np.asarray(particles, dtype=np.int64))
        q = particles.shape[0]
        points = np.atleast_2d(np.asarray(points, dtype=float))
        dim = points.shape[1]
        directions = _as_float_array(directions, (q, dim), "directions")
        norms = np.linalg.norm(directions, axis=1)
        if np.any(norms == 0):
            raise ValueError("penalty line `directions` must be non-zero vectors.")
        stiffness = _as_float_array(stiffness, (q,), "stiffness")
        if np.any(stiffness < 0):
            raise ValueError(f"penalty `stiffness` must be non-negative, got {stiffness.min()!r}.")
        return cls(particles, _as_float_array(points, (q, dim), "points"), directions / norms[:, None], stiffness)


@dataclass(frozen=True)
class Scene:
    """Immutable configuration of a mass-spring system.

    Attributes
    ----------
    mass : ndarray, shape (n,)
        Particle masses, kg (positive for free particles).
    pinned : ndarray of bool, shape (n,)
        Pinned particles never move.
    dim : int
        Spatial dimension (2 or 3).
    springs : Springs or None
    penalty_lines : PenaltyLines or None
    gravity : ndarray, shape (dim,)
        m/s^2.
    linear_damping : float
        Damping of every particle's velocity, ``f = -c v``, N s/m.
    handle : int or None
        Particle the dragging force acts on.
    """

    mass: np.ndarray
    pinned: np.ndarray
    dim: int
    springs: Springs | None = None
    penalty_lines: PenaltyLines | None = None
    gravity: np.ndarray | None = None
    linear_damping: float = 0.0
    handle: int | None = None

    def __post_init__(self):
        n = self.mass.shape[0]
        free_mass = self.mass[~self.pinned]
        if not np.all(np.isfinite(self.mass)) or np.any(free_mass <= 0):
            raise ValueError(f"free particles need positive finite `mass`, got {free_mass.min()!r}.")
        if self.springs is not None and self.springs.pairs.size and (
            self.springs.pairs.min() < 0 or self.springs.pairs.max() >= n
        ):
            raise ValueError(f"spring `pairs` must index particles 0..{n - 1}.")
        if self.handle is not None and not 0 <= self.handle < n:
            raise ValueError(f"`handle` must index a particle 0..{n - 1}, got {self.handle!r}.")
        if not (np.isfinite(self.linear_damping) and self.linear_damping >= 0):
            raise ValueError(f"`linear_damping` must be non-negative and finite, got {self.linear_damping!r}.")

    @property
    def n_particles(self) -> int:
        return self.mass.shape[0]


@dataclass(frozen=True)
class SecondOrderState:
    """Positions and velocities, flattened: ``x, v : ndarray, shape (n * dim,)``."""

    x: np.ndarray
    v: np.ndarray

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.v)))


@dataclass(frozen=True)
class ForceEvaluation:
    """``f`` (shape ``(ndof,)``) and the sparse Jacobians ``df/dx``, ``df/dv``.

    ``dfdx_values`` and ``dfdv_values`` are the Jacobians' values on the
    system's fixed sparsity pattern (:class:`SparsityPattern`), from which the
    implicit system matrix is formed without sparse arithmetic.
    """

    f: np.ndarray
    dfdx: sp.csr_matrix
    dfdv: sp.csr_matrix
    dfdx_values: np.ndarray | None = None
    dfdv_values: np.ndarray | None = None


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

    def matrix(self, values: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix((values, self.indices, self.indptr), shape=(self.ndof, self.ndof))

    def free_matrix(self, values: np.ndarray) -> sp.csr_matrix:
        """The matrix with these full-pattern values, restricted to the free dofs."""
        return sp.csr_matrix((values[self.free_slots], self.free_indices, self.free_indptr),
                             shape=(self.n_free, self.n_free))


class MassSpringSystem:
    """A scene plus the data derived from it.

    The derived data (mass per degree of freedom, the free dofs) are computed
    here once; a new scene makes a new system, so nothing can go stale.
    """

    order = 2

    #: Decoupled scenes with at most this many dofs take the closed-form path
    #: (a Python loop per dof: cheaper than numpy below this size).
    CLOSED_FORM_MAX_DOFS = 8

    #: Factorizations of a constant system matrix kept per step size.
    MAX_CACHED_FACTORIZATIONS = 8

    def __init__(self, scene: Scene, *, definite_jacobian: bool = False):
        """``definite_jacobian``: use the springs' symmetric negative semi-definite
        Jacobian approximation (see :func:`forces.spring_forces`), for CG."""
        self.definite_jacobian = definite_jacobian
        # Everything derived from the scene is computed here: a changed
        # stiffness, mass, step topology makes a new scene and so a new system,
        # which is the one place the derived data are invalidated.
        self.scene = scene
        self.ndof = scene.n_particles * scene.dim
        self.mass_per_dof = np.repeat(scene.mass, scene.dim)
        self.free_dofs = np.flatnonzero(~np.repeat(scene.pinned, scene.dim))
        self.decoupled = self._decoupled_coefficients()
        self.linear = self._has_constant_jacobians()
        zeros = np.zeros(self.ndof)
        terms = self.force_terms(zeros, zeros)
        dfdx_parts = [t.dfdx for t in terms if t.dfdx is not None]
        dfdv_parts = [t.dfdv for t in terms if t.dfdv is not None]
        rows = np.concatenate([p.rows for p in dfdx_parts + dfdv_parts] or [np.empty(0, dtype=np.int64)])
        cols = np.concatenate([p.cols for p in dfdx_parts + dfdv_parts] or [np.empty(0, dtype=np.int64)])
        self.pattern = SparsityPattern(self.ndof, rows, cols, self.free_dofs)
        self._dfdx_scatter = self._scatter(dfdx_parts)
        self._dfdv_scatter = self._scatter(dfdv_parts)
        self._mass_values = np.zeros(self.pattern.nnz)
        self._mass_values[self.pattern.diagonal] = self.mass_per_dof
        self._factorizations: dict[float, object] = {}
        self._compiled = self._compiled_spring_assembly(terms)
        self._free_mass_values = self._mass_values[self.pattern.free_slots]
        #: Powered one-step maps of a small linear scene (see closed_form.advance_linear_coupled).
        self.affine_powers: dict[tuple, np.ndarray] = {}

    #: Scenes with at least this many springs assemble them with the compiled
    #: kernel (integrator.compiled); below, numpy is fast enough and nothing compiles.
    COMPILED_MIN_SPRINGS = 5000

    def _compiled_spring_assembly(self, terms):
        """Slot indices for the compiled spring kernel, and the other forces' scatter, or None."""
        springs = self.scene.springs
        if springs is None or springs.pairs.shape[0] < self.COMPILED_MIN_SPRINGS or self.scene.dim != 3:
            return None
        spring_term, others = terms[0], terms[1:]
        s = springs.pairs.shape[0]
        slots = self.pattern.scatter(spring_term.dfdx.rows, spring_term.dfdx.cols)
        slots = np.ascontiguousarray(slots.reshape(4, s, 9).transpose(1, 0, 2))
        other_dfdx = [t.dfdx for t in others if t.dfdx is not None]
        other_dfdv = [t.dfdv for t in others if t.dfdv is not None]
        has_dfdv = bool(np.any(springs.damping != 0)) or bool(other_dfdv)
        return slots, self._scatter(other_dfdx), self._scatter(other_dfdv), has_dfdv

    def _scatter(self, parts):
        if not parts:
            return None
        return self.pattern.scatter(np.concatenate([p.rows for p in parts]), np.concatenate([p.cols for p in parts]))

    def _has_constant_jacobians(self) -> bool:
        """Linear forces only: zero-rest-length undamped springs, penalty lines, linear damping, gravity."""
        springs = self.scene.springs
        return springs is None or not springs.pairs.size or bool(
            np.all(springs.rest_length == 0) and np.all(springs.damping == 0))

    def _decoupled_coefficients(self):
        """``((kappa, gamma, m) per dof, constant force per dof)`` when every dof evolves on its own, else None.

        True without springs when each penalty line runs along a coordinate
        axis (its projector is diagonal): the force on a dof then depends only
        on that dof's position and velocity, linearly.
        """
        scene = self.scene
        if scene.springs is not None and scene.springs.pairs.size or self.ndof > self.CLOSED_FORM_MAX_DOFS:
            return None
        kappa = np.zeros(self.ndof)
        constant = np.zeros(self.ndof)
        if scene.gravity is not None:
            constant += (scene.mass[:, None] * scene.gravity[None, :]).ravel()
        if scene.penalty_lines is not None:
            p = scene.penalty_lines
            projector = np.eye(scene.dim)[None] - p.directions[:, :, None] * p.directions[:, None, :]
            if np.any(np.abs(projector - np.eye(scene.dim)[None] * np.diagonal(projector, axis1=1, axis2=2)[:, None, :]) > 0):
                return None
            for line, particle in enumerate(p.particles):
                dofs = particle * scene.dim + np.arange(scene.dim)
                diagonal = np.diagonal(projector[line])
                kappa[dofs] -= p.stiffness[line] * diagonal
                constant[dofs] += p.stiffness[line] * diagonal * p.points[line]
        pinned = np.repeat(scene.pinned, scene.dim)
        coefficients = tuple((float(kp), -float(scene.linear_damping), None if pin else float(m))
                             for kp, m, pin in zip(kappa, self.mass_per_dof, pinned))
        return coefficients, tuple(constant.tolist())

    def initial_state(self, positions, velocities=None) -> SecondOrderState:
        """The state at these positions and velocities; pinned particles get zero velocity
        (the steppers never change a pinned velocity, so a nonzero one would drag the pin along)."""
        shape = (self.scene.n_particles, self.scene.dim)
        x = _as_float_array(positions, shape, "positions").ravel()
        v = np.zeros(self.ndof) if velocities is None else _as_float_array(velocities, shape, "velocities").ravel()
        v[np.repeat(self.scene.pinned, self.scene.dim)] = 0.0
        return SecondOrderState(x, v)

    def force_terms(self, x: np.ndarray, v: np.ndarray, drag=None, *, springs: bool = True) -> list[F.ForceTerms]:
        """Every force acting, as kernel outputs (x, v flattened); the springs' first."""
        scene = self.scene
        shape = (scene.n_particles, scene.dim)
        xs, vs = x.reshape(shape), v.reshape(shape)
        terms = []
        if springs and scene.springs is not None and scene.springs.pairs.size:
            s = scene.springs
            terms.append(F.spring_forces(xs, vs, s.pairs, s.stiffness, s.rest_length, s.damping,
                                         definite=self.definite_jacobian))
        if scene.penalty_lines is not None:
            p = scene.penalty_lines
            terms.append(F.penalty_line_forces(xs, p.particles, p.points, p.directions, p.stiffness))
        if scene.linear_damping:
            terms.append(F.viscous_forces(vs, scene.linear_damping))
        if scene.gravity is not None:
            terms.append(F.gravity_forces(scene.mass, scene.gravity))
        if drag is not None and scene.handle is not None:
            terms.append(F.handle_forces(scene.n_particles, scene.handle, drag))
        return terms

    def evaluate(self, x: np.ndarray, v: np.ndarray, drag=None) -> ForceEvaluation:
        """Total force and Jacobians at ``(x, v)`` with dragging force ``drag``."""
        if self._compiled is not None:
            return self._evaluate_compiled(x, v, drag)
        terms = self.force_terms(x, v, drag)
        f = np.zeros(self.ndof)
        for term in terms:
            f += term.force.ravel()
        dfdx = self._values(self._dfdx_scatter, [t.dfdx for t in terms if t.dfdx is not None])
        dfdv = self._values(self._dfdv_scatter, [t.dfdv for t in terms if t.dfdv is not None])
        return ForceEvaluation(f, self._matrix(dfdx), self._matrix(dfdv), dfdx, dfdv)

    def _evaluate_compiled(self, x, v, drag) -> ForceEvaluation:
        slots, other_dfdx_scatter, other_dfdv_scatter, has_dfdv = self._compiled
        scene, nnz = self.scene, self.pattern.nnz
        springs = scene.springs
        shape = (scene.n_particles, scene.dim)
        force = np.zeros(shape)
        dfdx = np.zeros(nnz)
        dfdv = np.zeros(nnz) if has_dfdv else np.zeros(1)
        assemble_springs(x.reshape(shape), v.reshape(shape), springs.pairs[:, 0], springs.pairs[:, 1],
                         springs.stiffness, springs.rest_length, springs.damping, self.definite_jacobian,
                         slots, force, dfdx, dfdv)
        f = force.ravel()
        others = self.force_terms(x, v, drag, springs=False)
        for term in others:
            f += term.force.ravel()
        extra = self._values(other_dfdx_scatter, [t.dfdx for t in others if t.dfdx is not None])
        if extra is not None:
            dfdx += extra
        extra = self._values(other_dfdv_scatter, [t.dfdv for t in others if t.dfdv is not None])
        if extra is not None:
            dfdv += extra
        dfdv = dfdv if has_dfdv else None
        return ForceEvaluation(f, self._matrix(dfdx), self._matrix(dfdv), dfdx, dfdv)

    def _values(self, scatter, parts) -> np.ndarray | None:
        """Sum the triplet values into the pattern's slots (duplicates add up: blocks overlap).

        ``None`` when no force has this Jacobian (no damping: no damping Jacobian).
        """
        if scatter is None:
            return None
        values = np.concatenate([p.values for p in parts])
        return np.bincount(scatter, weights=values, minlength=self.pattern.nnz)

    def _matrix(self, values) -> sp.csr_matrix:
        if values is None:
            return sp.csr_matrix((self.ndof, self.ndof))  # stores nothing: products cost nothing
        return self.pattern.matrix(values)

    def system_values(self, evaluation: ForceEvaluation, h: float) -> np.ndarray:
        """Values of ``M - h df/dv - h^2 df/dx`` on the pattern (absent Jacobians skipped)."""
        values = self._mass_values
        if evaluation.dfdv_values is not None:
            values = values - h * evaluation.dfdv_values
        if evaluation.dfdx_values is not None:
            values = values - (h * h) * evaluation.dfdx_values
        return values

    def free_system_matrix(self, evaluation: ForceEvaluation, h: float) -> sp.csr_matrix:
        """``M - h df/dv - h^2 df/dx`` restricted to the free dofs."""
        if self._compiled is not None and evaluation.dfdx_values is not None:
            has_dfdv = evaluation.dfdv_values is not None
            values = free_system_values(self._free_mass_values, evaluation.dfdx_values,
                                        evaluation.dfdv_values if has_dfdv else evaluation.dfdx_values,
                                        self.pattern.free_slots, h, has_dfdv)
            return sp.csr_matrix((values, self.pattern.free_indices, self.pattern.free_indptr),
                                 shape=(self.pattern.n_free, self.pattern.n_free))
        return self.pattern.free_matrix(self.system_values(evaluation, h))

    def factorized_system(self, evaluation: ForceEvaluation, h: float):
        """SuperLU factors of the (constant) free-dof system matrix for step ``h``, computed once.

        Only for linear scenes, whose matrix does not depend on the state.
        """
        factors = self._factorizations.get(h)
        if factors is None:
            if len(self._factorizations) >= self.MAX_CACHED_FACTORIZATIONS:
                self._factorizations.clear()
            matrix = self.free_system_matrix(evaluation, h).tocsc()
            factors = self._factorizations[h] = spla.splu(matrix)
        return factors

    def energy(self, state: SecondOrderState) -> tuple[float, float]:
        """Kinetic and potential energy (springs, penalty lines, gravity), J."""
        scene = self.scene
        kinetic = 0.5 * float(np.sum(self.mass_per_dof * state.v**2))
        shape = (scene.n_particles, scene.dim)
        xs = state.x.reshape(shape)
        potential = 0.0
        if scene.springs is not None and scene.springs.pairs.size:
            s = scene.springs
            length = np.linalg.norm(xs[s.pairs[:, 0]] - xs[s.pairs[:, 1]], axis=1)
            potential += 0.5 * float(np.sum(s.stiffness * (length - s.rest_length) ** 2))
        if scene.penalty_lines is not None:
            p = scene.penalty_lines
            offset = xs[p.particles] - p.points
            along = np.einsum("qa,qa->q", offset, p.directions)[:, None] * p.directions
            potential += 0.5 * float(np.sum(p.stiffness * np.sum((offset - along) ** 2, axis=1)))
        if scene.gravity is not None:
            potential -= float(np.sum(scene.mass[:, None] * xs * scene.gravity[None, :]))
        return kinetic, potential

    def bind(self, drag=None) -> "BoundMassSpring":
        """The dynamics with the dragging force held at ``drag`` (shape ``(dim,)``)."""
        return BoundMassSpring(self, None if drag is None else np.asarray(drag, dtype=float))


@dataclass(frozen=True)
class BoundMassSpring:
    """A mass-spring system with its input held fixed: what a stepper integrates."""

    system: MassSpringSystem
    drag: np.ndarray | None = field(default=None)
    order = 2

    @property
    def mass_per_dof(self) -> np.ndarray:
        return self.system.mass_per_dof

    @property
    def free_dofs(self) -> np.ndarray:
        return self.system.free_dofs

    def evaluate(self, x: np.ndarray, v: np.ndarray) -> ForceEvaluation:
        return self.system.evaluate(x, v, self.drag)

    @property
    def linear(self) -> bool:
        return self.system.linear

    def free_system_matrix(self, evaluation, h):
        return self.system.free_system_matrix(evaluation, h)

    def factorized_system(self, evaluation, h):
        return self.system.factorized_system(evaluation, h)

    def _free_inverse_mass(self) -> np.ndarray:
        inverse = np.zeros(self.system.ndof)
        free = self.system.free_dofs
        inverse[free] = 1.0 / self.system.mass_per_dof[free]
        return inverse

    def first_order_rhs(self, t, y: np.ndarray) -> np.ndarray:
        """``y' = (v, M^-1 f(x, v))`` for ``y = (x, v)``, pinned dofs at rest: scipy's ``fun(t, y)``."""
        n = self.system.ndof
        return np.concatenate([y[n:], self._free_inverse_mass() * self.evaluate(y[:n], y[n:]).f])

    def first_order_jacobian(self, t, y: np.ndarray) -> sp.csc_matrix:
        """``[[0, I], [M^-1 df/dx, M^-1 df/dv]]`` (pinned rows zero), sparse: scipy's ``jac(t, y)``."""
        n = self.system.ndof
        evaluation = self.evaluate(y[:n], y[n:])
        inverse_mass = sp.diags(self._free_inverse_mass())
        return sp.bmat([[None, sp.identity(n)], [inverse_mass @ evaluation.dfdx, inverse_mass @ evaluation.dfdv]],
                       format="csc")

    def decoupled_modes(self):
        """Per-dof ``(kappa, gamma, m)`` and ``b`` of ``m p'' = b + kappa p + gamma v``, for the closed-form path."""
        decoupled = self.system.decoupled
        if decoupled is None:
            return None
        coefficients, constant = decoupled
        scene = self.system.scene
        if self.drag is None or scene.handle is None:
            return "second", coefficients, constant
        inputs = list(constant)
        first = scene.handle * scene.dim
        for axis, force in enumerate(self.drag.tolist()):
            inputs[first + axis] += force
        return "second", coefficients, inputs



def particle_on_line_scene(*, k: float, m: float = 1.0, c: float = 0.0) -> Scene:
    """One particle in the plane on the penalty line ``y = 0`` (the slides' example).

    ``m x'' = [fx, fy] + [0, -k y] - c v``.
    """
    return Scene(
        mass=np.array([float(m)]),
        pinned=np.array([False]),
        dim=2,
        penalty_lines=PenaltyLines.create([0], [[0.0, 0.0]], [[1.0, 0.0]], [k]),
        linear_damping=float(c),
        handle=0,
    )

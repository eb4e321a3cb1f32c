"""Second-order mass-spring systems ``M x'' = f(x, v)``: a scene plus what is derived from it.

* :class:`MassSpringSystem` -- a :class:`~integrator.model.scene.Scene` plus the data
  derived from it once (mass per dof, free dofs, the sparsity pattern, what
  the scene allows: decoupled dofs, constant Jacobians, the compiled spring
  assembly), and :meth:`MassSpringSystem.bind` to hold an input (the
  dragging force) fixed over a step;
* :class:`BoundMassSpring` -- that system with its input held and its force
  evaluation configured (which spring Jacobian, which assembly): what a
  method integrates.

The system decides no solver policy: which Jacobian and assembly a step uses
is the plan's choice (:func:`integrator.stepping.plan.plan`), the system only
provides them. Pinned particles are eliminated from the implicit systems
(their rows and columns are dropped) rather than held by stiff springs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..compiled import (assemble_springs, chunk_bounds, free_block_values, free_system_values,
                        linearization_misses, spring_energies, spring_terms)
from ..errors import SceneError
from . import forces as F
from .assembly import BlockLayout, ForceEvaluation, SpringBlocks, pattern_of, summed_values, triplet_slots
from .scene import MOTION, Scene, real_array
from .state import SecondOrderState


#: From this many springs of a 3-D scene the guard's sums over them (the elastic energies of
#: :meth:`MassSpringSystem.energy_balance`, :meth:`MassSpringSystem.linearization_error`) run compiled, on all
#: threads: numpy's gathers of both ends cost 15 ms or more of each check at cloth:100 (59 002 springs) by
#: cProfile, and the step took a third longer with them.
COMPILED_GUARD_MIN_SPRINGS = 10_000

#: How far the springs' entries in a step's implicit matrix may outweigh the masses they move. A
#: cluster of springs joined to the rest of a scene only by its particles' masses (or by much softer
#: springs) moves as a rigid body carried by those masses; in ``M - h df/dv - h^2 df/dx`` they sit beside
#: entries of ``h^2 k + h c``, which are known to about eps of themselves, so at a ratio ``rho`` of
#: entries to masses the masses, and the rigid motion with them, are known to about ``rho eps``; from
#: ``1 / eps`` (4.5e15) they are lost and the matrix is singular. Measured (issue 26) on two 1 kg
#: particles joined by a spring of K N/m and hung from a pin by one of 0 N/m, their fall over 0.2 s at
#: h = 1e-3 with the six linearized methods, against K = 1e10: off by up to 4e-4 of it for rho up to
#: 1e13, 3e-3 up to 5e13, 1.3% at 1e14, 5% at 5e14 and 34% at 1.6e15, every step with OK (a damping of
#: 1e18 N s/m instead, h c / m = 5e14: 5.5%). 2**46 (7.0e13, 1/64 of 1/eps; at it, the fall was off
#: by up to 0.3%) keeps the widest stiffness spread allowed, springs [1, 1e20, 1] N/m on 1 kg particles
#: at h = 1e-3 (rho = 5e13), and refuses the dumbbell of 1e21 N/m at that step. The Newton methods are
#: not held to it: their iterations correct the solve against the residual, where the masses are exact
#: (ESDIRK4's dumbbell fell right to 1e-9 m at rho = 5e19).
MASS_RESOLUTION_LIMIT = 2.0**46


@dataclass(frozen=True)
class StiffCluster:
    """Springs whose entries in a step's implicit matrix outweigh the masses they move by more than
    :data:`MASS_RESOLUTION_LIMIT` (:meth:`MassSpringSystem.stiff_cluster`): the motion those masses carry
    is lost in the matrix's round-off at that step.

    Attributes
    ----------
    step : float
        The step, s.
    spring : int
        The cluster's spring that most outweighs its own ends (the one its refusal names), of ``stiffness``
        N/m and ``damping`` N s/m, between the particles ``ends``.
    springs, particles : int
        How many springs join how many particles in the cluster.
    mass : float
        Its particles' masses, kg.
    ratio : float
        Its springs' entries ``h^2 k + h c`` over what holds it (its masses and the springs to the rest).
    softening : float
        The factor on the cluster's stiffness and damping at which none of its springs outweighs its own
        ends at this step (the cluster is then no longer one).
    needed_step : float
        The step at which none of its springs outweighs its own ends, s.
    """

    step: float
    spring: int
    ends: tuple[int, int]
    stiffness: float
    damping: float
    springs: int
    particles: int
    mass: float
    ratio: float
    softening: float
    needed_step: float

    def description(self) -> str:
        """What is wrong, naming the spring, its stiffness and the ratio (for a refusal)."""
        damped = f" and {self.damping:g} N s/m" if self.damping else ""
        joined = "" if self.springs == 1 else f"; one of {self.springs} springs joining {self.particles} particles"
        stiffer = "stiffer and more damped" if self.damping else "stiffer"
        return (f"spring {self.spring} of {self.stiffness:g} N/m{damped} (particles {self.ends[0]}-{self.ends[1]}"
                f"{joined}) is {stiffer} than double precision carries beside the {self.mass:.3g} kg it moves: "
                f"at steps of {self.step:g} s its entries in the implicit matrix (h^2 k + h c) are {self.ratio:.3g} "
                f"times the masses and springs that hold it, more than {MASS_RESOLUTION_LIMIT:.3g}, so the masses, "
                "and the motion they carry, are lost in the matrix's round-off")

    def softer(self) -> str:
        """The stiffness (and damping) at which this step would carry the cluster."""
        damped = f" and {at_most(self.damping * self.softening):g} N s/m" if self.damping else ""
        others = "" if self.springs == 1 else ", the cluster's other springs by the same factor"
        return f"at most {at_most(self.stiffness * self.softening):g} N/m{damped} at this step{others}"


def at_most(value: float) -> float:
    """``value`` to three significant digits, rounded down (within 0.5%): a limit a refusal names, so that the
    number as printed still passes (1.1863e-7 s is told as 1.18e-07, not 1.19e-07)."""
    return float(f"{0.995 * value:.3g}")


def driven_springs(scene: Scene) -> np.ndarray:
    """The springs with a motion port's particle at an end (int64 indices): those a driver moves."""
    moving = np.zeros(scene.n_particles, dtype=bool)
    moving[[port.particle for port in scene.ports if port.kind == MOTION]] = True
    if scene.springs is None or not moving.any():
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(moving[scene.springs.pairs].any(axis=1)).astype(np.int64)


class MassSpringSystem:
    """A scene plus the data derived from it.

    The derived data (mass per degree of freedom, the free dofs, the pattern)
    are computed here once; a new scene makes a new system, so nothing can go
    stale. The solve layers keep their own derived data of the system in
    :meth:`derived`, dropped with it.
    """

    order = 2

    def __init__(self, scene: Scene, *, definite_jacobian: bool | None = None):
        """``definite_jacobian``: ``True`` always use the springs' symmetric negative
        semi-definite Jacobian approximation (see :func:`forces.spring_forces`),
        which CG needs, ``False`` never; ``None`` (the default) leaves it to the
        plan (the definite one where the system is solved by CG)."""
        # Everything derived from the scene is computed here or in derived(): a
        # changed stiffness, mass or topology makes a new scene and so a new
        # system, which is the one place the derived data are invalidated.
        self.scene = scene
        self.ndof = scene.n_particles * scene.dim
        self.mass_per_dof = np.repeat(scene.mass, scene.dim)
        self.free_dofs = np.flatnonzero(~np.repeat(scene.prescribed, scene.dim))
        #: the particles the force inputs act on, in the inputs' order (the scene's, computed once)
        self.loaded_particles = self._loaded = scene.loaded_particles
        self.linear = self._has_constant_jacobians()
        #: motion ports move prescribed particles: the input is then a motion, whose work the guard takes
        #: by the trapezoidal rule over each step (not over a whole interval at once, as the matrix power would)
        self.driven = any(port.kind == MOTION for port in scene.ports)
        self.definite_jacobian_override = definite_jacobian
        springs = scene.springs
        self.n_springs = 0 if springs is None else int(springs.pairs.shape[0])
        zeros = np.zeros(self.ndof)
        terms = self.force_terms(zeros, zeros)
        dfdx_parts = [t.dfdx for t in terms if t.dfdx is not None]
        dfdv_parts = [t.dfdv for t in terms if t.dfdv is not None]
        self.pattern = pattern_of(self.ndof, dfdx_parts + dfdv_parts, self.free_dofs)
        self._dfdx_slots = triplet_slots(self.pattern, dfdx_parts)
        self._dfdv_slots = triplet_slots(self.pattern, dfdv_parts)
        self._mass_values = np.zeros(self.pattern.nnz)
        self._mass_values[self.pattern.diagonal] = self.mass_per_dof
        self._free_mass_values = self._mass_values[self.pattern.free_slots]
        # what the force-only evaluation needs of the scene, computed once
        self._gravity_force = (None if scene.gravity is None
                               else (scene.mass[:, None] * scene.gravity[None, :]).ravel())
        self._spring_scatter = (None if not self.n_springs else F.spring_scatter(springs.pairs, scene.dim))
        self._springs_damped = springs is not None and bool(np.any(springs.damping != 0))
        #: the springs with a motion port's particle at an end, through which a driver's motion does work on
        #: the scene (a pinned particle never moves: its springs do no such work)
        self._drive_springs = driven_springs(scene)
        self._derived: dict = {}
        self._stiff_clusters: dict[float, StiffCluster | None] = {}  # by step (stiff_cluster)
        #: The intervals a caller has stepped on this system, as plain keys (the
        #: stepping layer's memory; see :func:`integrator.stepping.execute.advance`).
        self.interval_history: set[tuple] = set()

    def derived(self, kind):
        """The derived data of type ``kind``, made by ``kind(self)`` at first use and kept with the system.

        The layers that solve a system keep their caches here (factorizations,
        powered maps, the kernels' arrays), so a new system starts with none.
        """
        found = self._derived.get(kind)
        if found is None:
            found = self._derived[kind] = kind(self)
        return found

    @property
    def compiled_assembly_possible(self) -> bool:
        """Whether the compiled spring kernel can assemble this scene (3-D, with springs)."""
        return self.scene.dim == 3 and self.n_springs > 0

    @cached_property
    def _compiled_slots(self):
        """Slot indices for the compiled spring kernel, and the other forces' triplet slots (built at first use)."""
        springs = self.scene.springs
        zeros = np.zeros(self.ndof)
        terms = self.force_terms(zeros, zeros)
        spring_term, others = terms[0], terms[1:]
        s = springs.pairs.shape[0]
        slots = self.pattern.scatter(spring_term.dfdx.rows, spring_term.dfdx.cols)
        slots = np.ascontiguousarray(slots.reshape(4, s, 9).transpose(1, 0, 2))
        other_dfdx = [t.dfdx for t in others if t.dfdx is not None]
        other_dfdv = [t.dfdv for t in others if t.dfdv is not None]
        has_dfdv = bool(np.any(springs.damping != 0)) or bool(other_dfdv)
        return slots, triplet_slots(self.pattern, other_dfdx), triplet_slots(self.pattern, other_dfdv), has_dfdv

    def _has_constant_jacobians(self) -> bool:
        """Linear forces only: zero-rest-length undamped springs, penalty lines, linear damping, gravity."""
        springs = self.scene.springs
        return springs is None or not springs.pairs.size or bool(
            np.all(springs.rest_length == 0) and np.all(springs.damping == 0))

    @cached_property
    def decoupled(self):
        """``((kappa, gamma, m) per dof, constant force per dof)`` when every dof evolves on its own, else None.

        True without springs when each penalty line runs along a coordinate
        axis (its projector is diagonal): the force on a dof then depends only
        on that dof's position and velocity, linearly. (Computed at first use:
        the plan asks only for scenes small enough for the closed form.)
        """
        scene = self.scene
        if self.n_springs:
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
        pinned = np.repeat(scene.prescribed, scene.dim)
        coefficients = tuple((float(kp), -float(scene.linear_damping), None if pin else float(m))
                             for kp, m, pin in zip(kappa, self.mass_per_dof, pinned))
        return coefficients, tuple(constant.tolist())

    def initial_state(self, positions, velocities=None) -> SecondOrderState:
        """The state at ``positions`` and ``velocities`` (each shape ``(n, dim)``; velocities default to rest).

        Pinned particles and motion ports get zero velocity: the steppers never change a
        prescribed velocity, so a nonzero one would drag the pin along (a motion port's is the
        driver's to set, :func:`integrator.stepping.ports.driven`). A wrong shape or
        a non-finite value raises :class:`~integrator.errors.SceneError`
        naming the argument (the scene's checks, :func:`integrator.model.scene.real_array`).
        """
        shape = (self.scene.n_particles, self.scene.dim)
        x = real_array(positions, shape, "positions").ravel()
        v = np.zeros(self.ndof) if velocities is None else real_array(velocities, shape, "velocities").ravel()
        v[np.repeat(self.scene.prescribed, self.scene.dim)] = 0.0
        state = SecondOrderState(x, v)
        self.check_representable(state, "the initial state")
        return state

    def overflowing_loads(self, drag=None) -> str | None:
        """Why no step can be checked, where a load's energy overflows double precision (else None).

        A particle of mass ``m`` under gravity ``g`` gains ``m |g|^2 t^2 / 2`` of kinetic energy in ``t``
        seconds, under a force ``F`` ``|F|^2 t^2 / (2 m)``: where ``m |g|^2`` or ``|F|^2 / m`` is beyond
        double precision, every step's energy is (issue 26: gravity of 1e300 m/s^2 was refused with
        "reduce `h`", which could not help).
        """
        scene = self.scene
        with np.errstate(over="ignore"):
            if scene.gravity is not None:
                per_second = float(np.max(scene.mass)) * float(scene.gravity @ scene.gravity)
                if not math.isfinite(per_second):
                    return (f"gravity of {float(np.max(np.abs(scene.gravity))):.3g} m/s^2 gives energies beyond double "
                            "precision (m |g|^2 overflows): no step can be checked; `gravity` must be smaller")
            if drag is not None and self._loaded.size:
                pulls = np.reshape(drag, (-1, scene.dim))
                per_second = float(np.max(np.sum(pulls**2, axis=1) / scene.mass[self._loaded]))
                if not math.isfinite(per_second):
                    return (f"a force input of {float(np.max(np.abs(pulls))):.3g} N gives energies "
                            "beyond double precision (|F|^2 / m overflows): no step can be checked")
        return None

    def check_representable(self, state: SecondOrderState, what: str) -> None:
        """SceneError when ``state``'s kinetic or elastic energy overflows double precision, or gravity's
        (:meth:`overflowing_loads`): its outputs (the energies, the strains) could not be given, and no step
        from it could be checked.

        Finite positions and velocities can still be beyond what a scene carries: velocities of
        1e200 m/s square to infinity (issue 26's scene file read an infinite kinetic energy before any step).
        """
        overflowing = self.overflowing_loads()
        if overflowing is not None:
            raise SceneError(overflowing)
        with np.errstate(over="ignore", invalid="ignore"):
            kinetic, elastic = self._kinetic_and_elastic(state)
        if not math.isfinite(kinetic):
            speed = float(np.max(np.abs(state.v)))
            raise SceneError(f"{what} has a kinetic energy beyond double precision (a velocity of {speed:.3g} m/s; "
                             "`velocities`, `particles.velocity` in a scene file)")
        if not math.isfinite(elastic):
            raise SceneError(f"{what} has an elastic energy beyond double precision (positions up to "
                             f"{float(np.max(np.abs(state.x))):.3g} m; `positions`, `particles.position` in a scene "
                             "file, or the stiffness)")

    #: Steps whose :meth:`stiff_cluster` is kept (a host varying its step keeps one per step)
    MAX_KEPT_STEPS = 256

    @cached_property
    def _spring_mass_ratios(self) -> tuple[float, float]:
        """The largest ``k / (m_a + m_b)`` and ``c / (m_a + m_b)`` over the springs between free particles, 1/s^2
        and 1/s: a step ``h`` below which no spring outweighs its ends' masses, the test every step pays."""
        scene = self.scene
        if not self.n_springs:
            return 0.0, 0.0
        s = scene.springs
        a, b = s.pairs[:, 0], s.pairs[:, 1]
        free = ~scene.prescribed[a] & ~scene.prescribed[b]
        if not free.any():
            return 0.0, 0.0
        with np.errstate(over="ignore"):
            ends = scene.mass[a[free]] + scene.mass[b[free]]
            return float(np.max(s.stiffness[free] / ends)), float(np.max(s.damping[free] / ends))

    def step_stiffness(self, step: float) -> float:
        """``step^2 k_max / m_min``: how stiff a step of ``step`` s makes the implicit matrix, the stiffest spring or
        penalty line against the lightest free particle (0 without either). Jacobi-CG's iterations grow as its
        square root; the planner gives the multigrid a mid-size scene where it is large
        (:data:`~integrator.linalg.policies.AMG_STIFFNESS_RATIO`)."""
        scene = self.scene
        stiffest = max([float(np.max(part.stiffness)) for part in (scene.springs, scene.penalty_lines)
                        if part is not None and part.stiffness.size] or [0.0])
        free = self.free_dofs
        lightest = float(np.min(self.mass_per_dof[free])) if free.size else math.inf
        return step * step * stiffest / lightest

    def stiff_cluster(self, step: float) -> StiffCluster | None:
        """The springs that a step of ``step`` s cannot carry beside the masses they move (the worst cluster of
        them), or None.

        In the step's matrix ``M - h df/dv - h^2 df/dx`` a spring between free particles adds entries of
        about ``e = h^2 k + h c`` to its ends' masses. A spring with ``e`` beyond
        :data:`MASS_RESOLUTION_LIMIT` times its ends' masses (and the viscous damping's ``h c``, which
        enters as mass does) joins them into a cluster that moves rigidly; the cluster's rigid motion is
        held by its masses and by the springs that tie it to the rest of the scene (one to a pinned or
        prescribed particle by its ``e``, one to a free particle by ``e`` in series with what holds that
        particle: its mass and its other springs). Where the cluster's entries are more than the limit times
        what holds it, that motion is round-off. A cluster held by a stiff spring to a pin (a hanging
        chain of equal springs) is not one: its entries are resolved against that spring's, and what
        double precision cannot carry there is the springs' force (:meth:`roundoff_note`).

        State-independent; kept per step.
        """
        if not self.n_springs or not step > 0:
            return None
        stiffness_ratio, damping_ratio = self._spring_mass_ratios
        with np.errstate(over="ignore"):
            if step * step * stiffness_ratio + step * damping_ratio <= MASS_RESOLUTION_LIMIT:
                return None  # (no spring outweighs its own ends: the test every step takes)
        kept = self._stiff_clusters
        if step not in kept:
            if len(kept) >= self.MAX_KEPT_STEPS:
                kept.clear()
            kept[step] = self._worst_cluster(float(step))
        return kept[step]

    def _worst_cluster(self, step: float) -> StiffCluster | None:
        scene, s = self.scene, self.scene.springs
        n = scene.n_particles
        a, b = s.pairs[:, 0], s.pairs[:, 1]
        free = ~scene.prescribed
        with np.errstate(over="ignore", invalid="ignore"):
            entries = step * step * s.stiffness + step * s.damping
            hold = np.where(free, scene.mass + step * scene.linear_damping, 0.0)
            stiff = free[a] & free[b] & (entries > MASS_RESOLUTION_LIMIT * (hold[a] + hold[b]))
            if not stiff.any():
                return None
            _, labels = connected_components(sp.coo_matrix((np.ones(int(stiff.sum())), (a[stiff], b[stiff])),
                                                           shape=(n, n)), directed=False)
            clustered = np.zeros(n, dtype=bool)
            clustered[a[stiff]] = clustered[b[stiff]] = True
            label = np.where(clustered, labels, -1)  # -1: in no cluster
            count = int(labels.max()) + 1
            internal = (label[a] >= 0) & (label[a] == label[b])
            entries_in = np.bincount(label[a][internal], weights=entries[internal], minlength=count)
            masses = np.bincount(label[clustered], weights=hold[clustered], minlength=count)
            # what each spring at a particle adds to its row, so that a free particle's hold is its mass and the others
            at_particle = np.bincount(a, weights=entries, minlength=n) + np.bincount(b, weights=entries, minlength=n)
            held = np.zeros(count)
            for end, other in ((a, b), (b, a)):
                tied = (label[end] >= 0) & ~internal
                other_hold = np.where(free[other], hold[other] + np.maximum(at_particle[other] - entries, 0.0), np.inf)
                in_series = np.where(np.isinf(other_hold), entries, entries * other_hold / (entries + other_hold))
                held += np.bincount(label[end][tied], weights=np.nan_to_num(in_series[tied]), minlength=count)
            ratio = np.where(np.isnan(entries_in), np.inf, entries_in) / (masses + held)
        ratio = np.where(np.isin(np.arange(count), label[clustered]), np.nan_to_num(ratio, nan=np.inf), 0.0)
        worst = int(np.argmax(ratio))
        if not ratio[worst] > MASS_RESOLUTION_LIMIT:
            return None
        members = np.flatnonzero(internal & (label[a] == worst))
        ends = scene.mass[a[members]] + scene.mass[b[members]]
        with np.errstate(over="ignore", invalid="ignore"):
            outweighs = entries[members] / (hold[a[members]] + hold[b[members]])
            # the step at which no spring of the cluster outweighs its ends: h^2 k / m + h c / m = limit
            k_ratio, c_ratio = float(np.max(s.stiffness[members] / ends)), float(np.max(s.damping[members] / ends))
            needed = 2.0 * MASS_RESOLUTION_LIMIT / (
                c_ratio + math.hypot(c_ratio, 2.0 * math.sqrt(k_ratio) * math.sqrt(MASS_RESOLUTION_LIMIT)))
        named = int(np.argmax(outweighs))
        spring = int(members[named])
        particles = np.flatnonzero(label == worst)
        return StiffCluster(step=step, spring=spring, ends=(int(a[spring]), int(b[spring])),
                            stiffness=float(s.stiffness[spring]), damping=float(s.damping[spring]),
                            springs=int(members.size), particles=int(particles.size),
                            mass=float(np.sum(scene.mass[particles])), ratio=float(ratio[worst]),
                            softening=float(MASS_RESOLUTION_LIMIT / outweighs[named]), needed_step=float(needed))

    def force_terms(self, x: np.ndarray, v: np.ndarray, drag=None, *, springs: bool = True,
                    definite: bool = False) -> list[F.ForceTerms]:
        """Every force acting, as kernel outputs (x, v flattened); the springs' first (``definite``: their Jacobian)."""
        scene = self.scene
        shape = (scene.n_particles, scene.dim)
        xs, vs = x.reshape(shape), v.reshape(shape)
        terms = []
        if springs and scene.springs is not None and scene.springs.pairs.size:
            s = scene.springs
            terms.append(F.spring_forces(xs, vs, s.pairs, s.stiffness, s.rest_length, s.damping,
                                         definite=definite))
        if scene.penalty_lines is not None:
            p = scene.penalty_lines
            terms.append(F.penalty_line_forces(xs, p.particles, p.points, p.directions, p.stiffness))
        if scene.linear_damping:
            terms.append(F.viscous_forces(vs, scene.linear_damping))
        if scene.gravity is not None:
            terms.append(F.gravity_forces(scene.mass, scene.gravity))
        if drag is not None and self._loaded.size:
            terms.append(F.handle_forces(scene.n_particles, self._loaded, drag))
        return terms

    def evaluate(self, x: np.ndarray, v: np.ndarray, drag=None, *, definite: bool = False,
                 compiled_assembly: bool = False) -> ForceEvaluation:
        """Total force and Jacobians at ``(x, v)`` with dragging force ``drag``.

        ``definite``: the springs' definite Jacobian; ``compiled_assembly``: the
        springs assembled by the compiled kernel (only where
        :attr:`compiled_assembly_possible`), the same values up to round-off.
        """
        if compiled_assembly:
            return self._evaluate_compiled(x, v, drag, definite)
        terms = self.force_terms(x, v, drag, definite=definite)
        f = np.zeros(self.ndof)
        for term in terms:
            f += term.force.ravel()
        dfdx = summed_values(self.pattern, self._dfdx_slots, [t.dfdx for t in terms if t.dfdx is not None])
        dfdv = summed_values(self.pattern, self._dfdv_slots, [t.dfdv for t in terms if t.dfdv is not None])
        return ForceEvaluation(f, self.pattern, dfdx, dfdv)

    def forces(self, x: np.ndarray, v: np.ndarray, drag=None) -> np.ndarray:
        """The total force alone at ``(x, v)``, shape (ndof,): no Jacobians (the stages between them need only this)."""
        scene = self.scene
        shape = (scene.n_particles, scene.dim)
        xs = x.reshape(shape)
        if self._spring_scatter is not None:
            s = scene.springs
            f = F.spring_force(xs, v.reshape(shape), s.pairs, s.stiffness, s.rest_length, s.damping,
                               scatter=self._spring_scatter, damped=self._springs_damped)
        else:
            f = np.zeros(self.ndof)
        if scene.penalty_lines is not None:
            p = scene.penalty_lines
            f += F.penalty_line_forces(xs, p.particles, p.points, p.directions, p.stiffness).force.ravel()
        if scene.linear_damping:
            f -= scene.linear_damping * v
        if self._gravity_force is not None:
            f += self._gravity_force
        if drag is not None and self._loaded.size:
            f.reshape(shape)[self._loaded] += np.reshape(drag, (-1, scene.dim))
        return f

    @cached_property
    def _springs_alone_have_jacobians(self) -> bool:
        """The springs are the only forces with a Jacobian, and the free dofs whole particles: the compiled
        evaluation keeps the springs' blocks (:class:`~.assembly.SpringBlocks`), the multigrid's matrix is
        gathered from them."""
        _, other_dfdx_slots, other_dfdv_slots, _ = self._compiled_slots
        return other_dfdx_slots is None and other_dfdv_slots is None and self.free_blocks() is not None

    def _evaluate_compiled(self, x, v, drag, definite: bool) -> ForceEvaluation:
        slots, other_dfdx_slots, other_dfdv_slots, has_dfdv = self._compiled_slots
        scene, nnz = self.scene, self.pattern.nnz
        springs = scene.springs
        shape = (scene.n_particles, scene.dim)
        if self._springs_alone_have_jacobians:
            force = np.empty(shape)
            count = springs.pairs.shape[0]
            F, K, D = np.empty((count, 3)), np.empty((count, 3, 3)), np.empty((count, 3, 3))
            ends = self.derived(SpringEnds)
            spring_terms(x.reshape(shape), v.reshape(shape), ends.first, ends.second, springs.stiffness,
                         springs.rest_length, springs.damping, definite, *ends.by_particle, force, F, K, D)
            f = force.ravel()
            for term in self.force_terms(x, v, drag, springs=False):
                f += term.force.ravel()
            blocks = SpringBlocks(K, D, ends, slots, has_dfdv)
            return ForceEvaluation(f, self.pattern, None, None, springs=blocks)
        force = np.zeros(shape)
        dfdx = np.zeros(nnz)
        dfdv = np.zeros(nnz) if has_dfdv else np.zeros(1)
        assemble_springs(x.reshape(shape), v.reshape(shape), springs.pairs[:, 0], springs.pairs[:, 1],
                         springs.stiffness, springs.rest_length, springs.damping, definite,
                         slots, force, dfdx, dfdv)
        f = force.ravel()
        others = self.force_terms(x, v, drag, springs=False)
        for term in others:
            f += term.force.ravel()
        extra = summed_values(self.pattern, other_dfdx_slots, [t.dfdx for t in others if t.dfdx is not None])
        if extra is not None:
            dfdx += extra
        extra = summed_values(self.pattern, other_dfdv_slots, [t.dfdv for t in others if t.dfdv is not None])
        if extra is not None:
            dfdv += extra
        return ForceEvaluation(f, self.pattern, dfdx, dfdv if has_dfdv else None)

    def system_values(self, evaluation: ForceEvaluation, h: float) -> np.ndarray:
        """Values of ``M - h df/dv - h^2 df/dx`` on the pattern (absent Jacobians skipped)."""
        values = self._mass_values
        if evaluation.dfdv_values is not None:
            values = values - h * evaluation.dfdv_values
        if evaluation.dfdx_values is not None:
            values = values - (h * h) * evaluation.dfdx_values
        return values

    def free_system_values(self, evaluation: ForceEvaluation, h: float, *, compiled_assembly: bool = False,
                           blocks: BlockLayout | None = None) -> np.ndarray:
        """Values of ``M - h df/dv - h^2 df/dx`` restricted to the free dofs, in the free pattern's layout (or in
        ``blocks``, :meth:`free_blocks`).

        ``compiled_assembly``: formed in one compiled pass (as the evaluation was assembled)."""
        slots = self.pattern.free_slots if blocks is None else blocks.slots
        if blocks is not None and evaluation.springs is not None:
            free = self.derived(FreeBlocks)
            out = np.empty((blocks.indices.size, 3, 3))
            springs = evaluation.springs
            free_block_values(springs.K, springs.D, springs.damped, free.diagonal_mass, h, blocks.indptr,
                              free.diagonal, *free.incidence, out)
            return out.reshape(-1)
        if compiled_assembly and evaluation.dfdx_values is not None:
            has_dfdv = evaluation.dfdv_values is not None
            mass = self._free_mass_values if blocks is None else self.derived(FreeBlocks).mass
            return free_system_values(mass, evaluation.dfdx_values,
                                      evaluation.dfdv_values if has_dfdv else evaluation.dfdx_values,
                                      slots, h, has_dfdv)
        values = self.system_values(evaluation, h)
        return values[slots] if blocks is None else np.where(slots >= 0, values[slots], 0.0)

    def free_blocks(self) -> BlockLayout | None:
        """The free pattern as 3x3 blocks of free particles (:class:`~.assembly.BlockLayout`), or None."""
        return self.derived(FreeBlocks).layout

    def free_system_matrix(self, evaluation: ForceEvaluation, h: float, *, compiled_assembly: bool = False,
                           blocked: bool = False) -> sp.spmatrix:
        """``M - h df/dv - h^2 df/dx`` restricted to the free dofs: CSR, or BSR of 3x3 blocks where ``blocked``
        and the free dofs are whole particles of a 3-D scene (:meth:`free_blocks`; the multigrid's layout)."""
        pattern = self.pattern
        blocks = self.free_blocks() if blocked else None
        values = self.free_system_values(evaluation, h, compiled_assembly=compiled_assembly, blocks=blocks)
        if blocks is not None:
            return blocks.matrix(values)
        return sp.csr_matrix((values, pattern.free_indices, pattern.free_indptr), shape=(pattern.n_free, pattern.n_free))

    def energy(self, state: SecondOrderState) -> tuple[float, float]:
        """Kinetic and potential energy (springs, penalty lines, gravity), J."""
        kinetic, potential = self._kinetic_and_elastic(state)
        scene = self.scene
        if scene.gravity is not None:
            xs = state.x.reshape(scene.n_particles, scene.dim)
            potential -= float(np.sum(scene.mass[:, None] * xs * scene.gravity[None, :]))
        return kinetic, potential

    def energy_balance(self, before: SecondOrderState, after: SecondOrderState, drag=None) -> tuple[float, float]:
        """``(gain, scale)`` of a step from ``before`` to ``after`` with the dragging force ``drag`` held, J.

        ``gain``: the energy the step created, the change of kinetic and elastic
        energy (springs, penalty lines) less the work of gravity and of the
        dragging force over the step's displacements. A passive scene (springs
        damped along themselves, linear damping, penalty lines, gravity, a
        constant dragging force) cannot create energy: the exact motion has
        ``gain <= 0`` (damping dissipates). ``scale``: the energy the step moved,
        ``KE + V`` before and after plus the magnitudes of the works (gravity's
        particle by particle), against which a gain is measured. Works are taken
        from the displacements, not as differences of potentials whose origin is
        arbitrary.
        """
        if self._compiled_guard:
            kinetic0, kinetic1 = self._kinetic(before), self._kinetic(after)
            elastic0, elastic1 = self._spring_sums(spring_energies, before, after, np.sum)
            elastic0, elastic1 = elastic0 + self._penalty_energy(before), elastic1 + self._penalty_energy(after)
        else:
            kinetic0, elastic0 = self._kinetic_and_elastic(before)
            kinetic1, elastic1 = self._kinetic_and_elastic(after)
        scene = self.scene
        displacement = (after.x - before.x).reshape(scene.n_particles, scene.dim)
        work = 0.0
        moved = 0.0
        if scene.gravity is not None:
            # (a prescribed particle's weight is its driver's to carry)
            particle_work = np.where(scene.prescribed, 0.0, scene.mass * (displacement @ scene.gravity))
            work, moved = float(np.sum(particle_work)), float(np.sum(np.abs(particle_work)))
        for part in (self._load_work(drag, displacement), self.drive_work(before, after)):
            work, moved = work + part, moved + abs(part)
        gain = (kinetic1 - kinetic0) + (elastic1 - elastic0) - work
        return gain, kinetic0 + kinetic1 + elastic0 + elastic1 + moved

    def _load_work(self, drag, displacement: np.ndarray) -> float:
        """The work of the force inputs (held over the step) over the loaded particles' displacements."""
        if drag is None or not self._loaded.size:
            return 0.0
        return float(np.sum(np.reshape(drag, (-1, self.scene.dim)) * displacement[self._loaded]))

    def roundoff_note(self, state: SecondOrderState, drag=None) -> str | None:
        """Why no step can be physical, where that is the springs' round-off (else None).

        A spring's length is known to about ``eps`` of itself, so its force to about ``k l eps``.
        Where that is more than a tenth of the loads (the heaviest weight, the largest force input),
        the guard sees the round-off as created energy or a left linearization at any step, and
        halving cannot help: the scene is stiffer than double precision carries for its loads.
        Before that, loads whose energies overflow (:meth:`overflowing_loads`).
        """
        overflowing = self.overflowing_loads(drag)
        if overflowing is not None:
            return overflowing
        scene = self.scene
        if not self.n_springs:
            return None
        s = scene.springs
        xs = state.x.reshape(scene.n_particles, scene.dim)
        length = np.maximum(np.linalg.norm(xs[s.pairs[:, 0]] - xs[s.pairs[:, 1]], axis=1), s.rest_length)
        noise = s.stiffness * length * np.finfo(float).eps
        worst = int(np.argmax(noise))
        free = ~scene.prescribed
        loads = 0.0 if scene.gravity is None else float(np.max(scene.mass[free]) * np.linalg.norm(scene.gravity))
        if drag is not None and self._loaded.size:
            loads = max(loads, float(np.max(np.linalg.norm(np.reshape(drag, (-1, scene.dim)), axis=1))))
        if not noise[worst] > 0.1 * loads:
            return None
        return (f"the springs' round-off is larger than the forces that move the scene: spring {worst} of "
                f"{s.stiffness[worst]:g} N/m and {length[worst]:g} m is known to {length[worst] * np.finfo(float).eps:.2g} m, "
                f"a force of {noise[worst]:.3g} N, against loads of {loads:.3g} N; double precision cannot carry "
                "these springs at any step: make them softer, or rigid links of a coarser scene")

    def drive_work(self, before: SecondOrderState, after: SecondOrderState) -> float:
        """The work the drivers of prescribed particles did on the scene over a step, J.

        A prescribed particle moves at its constant velocity over a step, and its driver holds it
        there against the springs joined to it: the driver's force is minus theirs, ``-f_e``, and
        its work ``-f_e . dx_e``, with ``f_e`` by the trapezoidal rule over the step's ends (the
        step's own error). Zero where nothing prescribed moves (a pinned particle).
        """
        if not self._drive_springs.size:
            return 0.0
        scene = self.scene
        shape = (scene.n_particles, scene.dim)
        moved = (after.x - before.x).reshape(shape)
        mean = 0.5 * (self.end_forces(before, self._drive_springs) + self.end_forces(after, self._drive_springs))
        pairs = scene.springs.pairs[self._drive_springs]
        work = 0.0
        for end in (0, 1):
            ends = pairs[:, end]
            on_prescribed = scene.prescribed[ends]
            work -= float(np.sum(mean[on_prescribed, end] * moved[ends[on_prescribed]]))
        return work

    def end_forces(self, state: SecondOrderState, springs: np.ndarray) -> np.ndarray:
        """The force each of ``springs`` (indices) exerts on each of its two ends, elastic and damping,
        shape ``(len(springs), 2, dim)`` (the second end's is minus the first's)."""
        scene = self.scene
        s = scene.springs
        shape = (scene.n_particles, scene.dim)
        xs, vs = state.x.reshape(shape), state.v.reshape(shape)
        a, b = s.pairs[springs, 0], s.pairs[springs, 1]
        d = xs[b] - xs[a]
        length = np.linalg.norm(d, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(length[:, None] > 0, d / length[:, None], 0.0)
        along = np.einsum("sa,sa->s", vs[b] - vs[a], u)
        on_a = (s.stiffness[springs] * (length - s.rest_length[springs]) + s.damping[springs] * along)[:, None] * u
        return np.stack([on_a, -on_a], axis=1)

    def interval_growth(self, before: SecondOrderState, after: SecondOrderState, seconds: float,
                        drag=None) -> tuple[float, float]:
        """``(gain, held)`` of an interval of ``seconds`` from ``before`` to ``after``, the input held, J.

        ``gain``: the energy the interval created, as :meth:`energy_balance` (gravity and the
        dragging force are constant over it, so their works follow from the end points).
        ``held``: the energy the scene held at the start, plus those works' magnitude, plus the
        kinetic energy the loads alone give its particles in ``seconds`` (``m |g|^2 t^2 / 2``, and
        the dragging force's on the handle): what a correct first-order step from rest may create.
        """
        gain, _ = self.energy_balance(before, after, drag)
        kinetic0, elastic0 = self._kinetic_and_elastic(before)
        scene = self.scene
        displacement = (after.x - before.x).reshape(scene.n_particles, scene.dim)
        works, loads = 0.0, 0.0
        if scene.gravity is not None:
            works += float(np.sum(np.abs(scene.mass * (displacement @ scene.gravity))))
            loads += 0.5 * float(np.sum(scene.mass)) * float(scene.gravity @ scene.gravity) * seconds**2
        works += abs(self._load_work(drag, displacement)) + abs(self.drive_work(before, after))
        if drag is not None and self._loaded.size:
            pulls = np.reshape(drag, (-1, scene.dim))
            loads += 0.5 * float(np.sum(np.sum(pulls**2, axis=1) / scene.mass[self._loaded])) * seconds**2
        return gain, kinetic0 + elastic0 + works + loads

    def linearization_error(self, before: SecondOrderState, after: SecondOrderState, h: float,
                            drag=None) -> tuple[float, float]:
        """``(error, scale)``: how wrong a linear model at ``before`` is about the springs' forces at ``after``, N.

        ``error``: the largest ``k |l1 - (l0 + u0 . dd)|`` over the springs, the
        tension the model linear in the displacement ``dd`` misses (a link
        turned by ``theta`` and moved straight is ``l0 theta^2 / 2`` longer than
        the model says: on a stiff spring, a large force). ``scale``: the forces
        the step involves, the loads (weights and the dragging force), the
        largest tension at ``before`` and the step's momentum change per
        second ``sum m |dv| / h``. A step computed with the Jacobian at
        ``before`` (a linearized method) is only as good as that model.
        """
        scene = self.scene
        dv = (after.v - before.v).reshape(scene.n_particles, scene.dim)
        scale = float(np.sum(scene.mass * np.linalg.norm(dv, axis=1))) / h
        if scene.gravity is not None:
            scale += float(np.sum(scene.mass)) * float(np.linalg.norm(scene.gravity))
        if drag is not None and self._loaded.size:
            scale += float(np.sum(np.linalg.norm(np.reshape(drag, (-1, scene.dim)), axis=1)))
        if not self.n_springs:
            return 0.0, scale
        if self._compiled_guard:
            error, tension = self._spring_sums(linearization_misses, before, after, np.max)
            return float(error), scale + float(tension)
        s = scene.springs
        x0 = before.x.reshape(scene.n_particles, scene.dim)
        x1 = after.x.reshape(scene.n_particles, scene.dim)
        d0 = x0[s.pairs[:, 0]] - x0[s.pairs[:, 1]]
        d1 = x1[s.pairs[:, 0]] - x1[s.pairs[:, 1]]
        l0, l1 = np.linalg.norm(d0, axis=1), np.linalg.norm(d1, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            along = np.where(l0 > 0, np.einsum("sa,sa->s", d0, d1 - d0) / l0, 0.0)
        tension = s.stiffness * np.abs(l0 - s.rest_length)
        error = s.stiffness * np.abs(l1 - (l0 + along))
        return float(np.max(error)), scale + float(np.max(tension))

    def _kinetic_and_elastic(self, state: SecondOrderState) -> tuple[float, float]:
        scene = self.scene
        xs = state.x.reshape(scene.n_particles, scene.dim)
        elastic = 0.0
        if self.n_springs:
            s = scene.springs
            length = np.linalg.norm(xs[s.pairs[:, 0]] - xs[s.pairs[:, 1]], axis=1)
            elastic += 0.5 * float(np.sum(s.stiffness * (length - s.rest_length) ** 2))
        return self._kinetic(state), elastic + self._penalty_energy(state)

    def _kinetic(self, state: SecondOrderState) -> float:
        return 0.5 * float(np.sum(self.mass_per_dof * state.v**2))

    def _penalty_energy(self, state: SecondOrderState) -> float:
        scene = self.scene
        if scene.penalty_lines is None:
            return 0.0
        p = scene.penalty_lines
        offset = state.x.reshape(scene.n_particles, scene.dim)[p.particles] - p.points
        along = np.einsum("qa,qa->q", offset, p.directions)[:, None] * p.directions
        return 0.5 * float(np.sum(p.stiffness * np.sum((offset - along) ** 2, axis=1)))

    @cached_property
    def _compiled_guard(self) -> bool:
        """Whether the guard's sums over the springs run compiled (:data:`COMPILED_GUARD_MIN_SPRINGS`)."""
        return self.scene.dim == 3 and self.n_springs >= COMPILED_GUARD_MIN_SPRINGS

    def _spring_sums(self, kernel, before: SecondOrderState, after: SecondOrderState, combine) -> np.ndarray:
        """``kernel``'s two per-chunk figures over the springs (:func:`integrator.kernels.forces.spring_energies`,
        :func:`~integrator.kernels.forces.linearization_misses`) from ``before`` to ``after``, each combined over the
        chunks in their order (``np.sum`` or ``np.max``): the same bits at every thread count."""
        springs, ends = self.scene.springs, self.derived(SpringEnds)
        figures = np.empty((ends.chunks.size - 1, 2))
        kernel(before.x, after.x, ends.first, ends.second, springs.stiffness, springs.rest_length, ends.chunks,
               figures)
        return combine(figures, axis=0)

    def bind(self, drag=None, *, definite_jacobian: bool | None = None,
             compiled_assembly: bool = False) -> "BoundMassSpring":
        """The dynamics with the dragging force held at ``drag`` (shape ``(dim,)``).

        Its force evaluation takes the exact spring Jacobian (or the one the
        constructor's ``definite_jacobian`` fixed) and numpy's assembly unless
        told otherwise; a plan configures it for its solve
        (:meth:`BoundMassSpring.configured`, or a plan's choices passed here).
        """
        definite = bool(self.definite_jacobian_override) if definite_jacobian is None else definite_jacobian
        return BoundMassSpring(self, self.checked_drag(drag),
                               definite_jacobian=definite, compiled_assembly=compiled_assembly)

    def checked_drag(self, drag) -> np.ndarray | None:
        """``drag`` as the flat float array the dynamics hold (None stays None: no input force).

        Raises
        ------
        ValueError
            If it does not hold one ``dim``-D force per loaded particle.
        """
        if drag is None:
            return None
        drag = np.asarray(drag, dtype=float).ravel()
        if drag.size != self._loaded.size * self.scene.dim:
            raise ValueError(f"`drag` must hold a {self.scene.dim}-D force for each of the "
                             f"{self._loaded.size} loaded particle(s), got {drag.size} numbers")
        return drag


class FreeBlocks:
    """``system.derived(FreeBlocks)``: the free pattern as 3x3 blocks (``layout``, None unless the scene is 3-D
    and its free dofs are whole particles) and the mass matrix's values in it (``mass``), made at first use;
    and, for gathering the springs' blocks into it by rows (:func:`integrator.kernels.forces.free_block_values`),
    each row's ``diagonal`` block and the ``incidence`` of springs and rows."""

    def __init__(self, system: MassSpringSystem):
        pattern = system.pattern
        self.layout = BlockLayout.of(pattern, system.free_dofs) if system.scene.dim == 3 else None
        self.mass = None if self.layout is None else self.layout.mass(system._free_mass_values)
        self._particles = system.scene.n_particles
        springs = system.scene.springs
        self._pairs = springs.pairs if springs is not None else np.zeros((0, 2), dtype=np.int64)
        self._free_particles = system.free_dofs[::3] // 3 if self.layout is not None else None

    @cached_property
    def _block_keys(self) -> np.ndarray:
        """``row * rows + column`` of each block of the layout, ascending (rows, then columns within a row)."""
        layout = self.layout
        rows = layout.indptr.size - 1
        return np.repeat(np.arange(rows), np.diff(layout.indptr)) * rows + layout.indices

    def _block(self, row: np.ndarray, column: np.ndarray) -> np.ndarray:
        """The layout's block at each ``(row, column)`` (-1 where ``column`` is -1, a pinned particle)."""
        rows = self.layout.indptr.size - 1
        found = np.searchsorted(self._block_keys, row * rows + np.maximum(column, 0))
        return np.where(column >= 0, found, -1).astype(np.int64)

    @cached_property
    def diagonal(self) -> np.ndarray:
        rows = np.arange(self.layout.indptr.size - 1)
        return self._block(rows, rows)

    @cached_property
    def diagonal_mass(self) -> np.ndarray:
        """The mass matrix's diagonal blocks, shape (rows, 3, 3) (it has no others)."""
        return np.ascontiguousarray(self.mass.reshape(-1, 3, 3)[self.diagonal])

    @cached_property
    def incidence(self) -> tuple:
        """``(indptr, spring, block)``: row ``a``'s springs, ``spring[indptr[a]:indptr[a + 1]]`` (in the springs'
        order), and the block of row ``a`` at each one's other end (-1: pinned)."""
        rows = self.layout.indptr.size - 1
        row_of_particle = np.full(self._particles, -1, dtype=np.int64)
        row_of_particle[self._free_particles] = np.arange(rows)
        ends = row_of_particle[self._pairs]  # (s, 2): each end's row, -1 where pinned
        spring = np.concatenate([np.arange(ends.shape[0])] * 2)
        row, other = np.concatenate([ends[:, 0], ends[:, 1]]), np.concatenate([ends[:, 1], ends[:, 0]])
        kept = np.flatnonzero(row >= 0)
        order = kept[np.argsort(row[kept], kind="stable")]
        indptr = np.searchsorted(row[order], np.arange(rows + 1)).astype(np.int64)
        return indptr, spring[order].astype(np.int64), self._block(row[order], other[order])


class SpringEnds:
    """``system.derived(SpringEnds)``: each spring's ``first`` and ``second`` particle (contiguous: the compiled
    loops read them a third faster than the pairs' columns), and ``by_particle``, ``(indptr, spring, sign)``:
    particle ``p``'s springs, ``spring[indptr[p]:indptr[p + 1]]``, each with +1 where ``p`` is its first end and
    -1 where its second, so that each particle's force is gathered from its springs (every particle, pinned too).
    """

    def __init__(self, system: MassSpringSystem):
        pairs = system.scene.springs.pairs
        count = pairs.shape[0]
        self.first, self.second = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
        particle = np.concatenate([self.first, self.second])
        order = np.argsort(particle, kind="stable")
        spring = np.concatenate([np.arange(count)] * 2)[order].astype(np.int64)
        sign = np.concatenate([np.ones(count), -np.ones(count)])[order]
        indptr = np.searchsorted(particle[order], np.arange(system.scene.n_particles + 1)).astype(np.int64)
        self.by_particle = (indptr, spring, sign)
        #: the springs in chunks (at most 64, of about 1 024 springs or more), by their count alone, for sums over
        #: them on all threads that come out the same at every thread count (:meth:`MassSpringSystem._spring_sums`)
        self.chunks = chunk_bounds(count, 64, 1024)


@dataclass(frozen=True)
class BoundMassSpring:
    """A mass-spring system with its input held fixed: what a method integrates.

    The second-order dynamics contract: ``order = 2``, ``system`` (the
    :class:`MassSpringSystem`), ``evaluate(x, v)`` (force and Jacobians),
    ``forces(x, v)`` (force alone), ``free_system_values(evaluation, tau)`` and
    ``free_system_matrix(evaluation, tau)`` (Baraff-Witkin's matrix on the free
    dofs) and ``decoupled_modes()``. ``definite_jacobian`` and
    ``compiled_assembly`` say how the force Jacobians are evaluated
    (:meth:`MassSpringSystem.evaluate`).
    """

    system: MassSpringSystem
    drag: np.ndarray | None = field(default=None)
    definite_jacobian: bool = False
    compiled_assembly: bool = False
    order = 2

    def configured(self, *, definite_jacobian: bool, compiled_assembly: bool) -> "BoundMassSpring":
        """These dynamics with the force evaluation a plan chose (``self`` when it is already that)."""
        if (definite_jacobian, compiled_assembly) == (self.definite_jacobian, self.compiled_assembly):
            return self
        return dataclasses.replace(self, definite_jacobian=definite_jacobian, compiled_assembly=compiled_assembly)

    @property
    def mass_per_dof(self) -> np.ndarray:
        return self.system.mass_per_dof

    @property
    def free_dofs(self) -> np.ndarray:
        return self.system.free_dofs

    def evaluate(self, x: np.ndarray, v: np.ndarray) -> ForceEvaluation:
        return self.system.evaluate(x, v, self.drag, definite=self.definite_jacobian,
                                    compiled_assembly=self.compiled_assembly)

    def free_system_values(self, evaluation: ForceEvaluation, tau: float) -> np.ndarray:
        return self.system.free_system_values(evaluation, tau, compiled_assembly=self.compiled_assembly)

    def energy_balance(self, before: SecondOrderState, after: SecondOrderState) -> tuple[float, float]:
        """``(gain, scale)`` of a step with this input held (:meth:`MassSpringSystem.energy_balance`)."""
        return self.system.energy_balance(before, after, self.drag)

    def interval_growth(self, before: SecondOrderState, after: SecondOrderState, seconds: float) -> tuple[float, float]:
        """:meth:`MassSpringSystem.interval_growth` with this input held."""
        return self.system.interval_growth(before, after, seconds, self.drag)

    def linearization_error(self, before: SecondOrderState, after: SecondOrderState, h: float) -> tuple[float, float]:
        """:meth:`MassSpringSystem.linearization_error` of a step of ``h`` with this input held."""
        return self.system.linearization_error(before, after, h, self.drag)

    def free_system_matrix(self, evaluation: ForceEvaluation, tau: float, *, blocked: bool = False) -> sp.spmatrix:
        return self.system.free_system_matrix(evaluation, tau, compiled_assembly=self.compiled_assembly,
                                              blocked=blocked)

    def forces(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.system.forces(x, v, self.drag)

    def _free_inverse_mass(self) -> np.ndarray:
        inverse = np.zeros(self.system.ndof)
        free = self.system.free_dofs
        inverse[free] = 1.0 / self.system.mass_per_dof[free]
        return inverse

    def first_order_rhs(self, t, y: np.ndarray) -> np.ndarray:
        """``y' = (v, M^-1 f(x, v))`` for ``y = (x, v)``, pinned dofs at rest: scipy's ``fun(t, y)``.

        Forces only (no Jacobian is assembled), as a fair right-hand side for the peers.
        """
        n = self.system.ndof
        return np.concatenate([y[n:], self._free_inverse_mass() * self.forces(y[:n], y[n:])])

    def first_order_jacobian(self, t, y: np.ndarray) -> sp.csc_matrix:
        """``[[0, I], [M^-1 df/dx, M^-1 df/dv]]`` (pinned rows zero), sparse: scipy's ``jac(t, y)``."""
        n = self.system.ndof
        evaluation = self.evaluate(y[:n], y[n:])
        inverse_mass = sp.diags(self._free_inverse_mass())
        return sp.bmat([[None, sp.identity(n)], [inverse_mass @ evaluation.dfdx, inverse_mass @ evaluation.dfdv]],
                       format="csc")

    def decoupled_modes(self):
        """Per-dof ``(kappa, gamma, m)`` and ``b`` of ``m p'' = b + kappa p + gamma v``, for the closed form; None when coupled."""
        decoupled = self.system.decoupled
        if decoupled is None:
            return None
        coefficients, constant = decoupled
        scene = self.system.scene
        loaded = self.system.loaded_particles
        if self.drag is None or not loaded.size:
            return "second", coefficients, constant
        inputs = np.array(constant)
        inputs.reshape(-1, scene.dim)[loaded] += self.drag.reshape(loaded.size, scene.dim)
        return "second", coefficients, tuple(inputs.tolist())

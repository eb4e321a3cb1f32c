"""Coupling ports: a prescribed motion put into a state, and the force the scene pulls a driver with.

A motion port's particle is prescribed (:attr:`integrator.model.scene.Scene.prescribed`): the
solve does not have its degrees of freedom, and every stepper keeps a prescribed velocity and
moves the position with it exactly. So a communication step from ``t_n`` follows the driver's
input as

    x(t) = x_in + v_in (t - t_n),   v(t) = v_in,

the inputs held (zero-order hold on the velocity, first-order hold on the position):
:func:`driven` puts them into the state at ``t_n``.

**The reaction.** The force a scene pulls a driver with is what its springs exert on the port's
particle. Two values are published per motion port:

* the *end* force, the springs' (elastic and damping) force on the particle in the state at the
  end of the step;
* the *mean* force over the step, the impulse the scene gave the driver divided by ``H``
  (:meth:`PortLedger.reactions`). It is the default because momentum is then conserved across the
  coupling: what the driver receives over a step is exactly what the scene's free particles lost
  through the port, so a coupled pair neither gains nor loses momentum at the coupling however
  long the communication step, where the end force sampled once per step is only right to the
  step's first order.

The impulse is taken from the scene's momentum balance, which the integrator keeps exactly for
every one-step method (the springs between free particles cancel pairwise, in their forces and
in their Jacobians alike): over a step the free particles' momentum changes by

    dP = H (sum of weights + force inputs) - c (sum of displacements) + I_ports + I_anchors + I_lines

(gravity and the force inputs are held; the linear damping ``-c v`` integrates to ``-c dx``). A
scene whose only contact with the outside is one motion port gives that port's impulse exactly.
Where there are several contacts (motion ports, pinned anchors, penalty lines on free particles)
the balance fixes their sum; each contact's share is the trapezoidal rule of its force over the
step's ends, the remainder of the sum spread over the contacts in proportion to their stiffness.
"""

from __future__ import annotations

import numpy as np

from .forces import penalty_line_forces
from .scene import MOTION
from .state import SecondOrderState


def driven(system, state: SecondOrderState, positions: np.ndarray, velocities: np.ndarray) -> SecondOrderState:
    """``state`` with each motion port's particle at ``positions`` moving at ``velocities`` (shape (m, dim),
    in the order of the scene's motion ports); ``state`` itself is not changed."""
    dofs = system.derived(PortLedger).motion_dofs
    if not dofs.size:
        return state
    x, v = state.x.copy(), state.v.copy()
    x[dofs] = np.ravel(positions)
    v[dofs] = np.ravel(velocities)
    return SecondOrderState(x, v)


class PortLedger:
    """What the reactions of one system's motion ports need of its scene, worked out once (a :meth:`derived`
    of the system): each contact's springs to free particles, and its stiffness."""

    def __init__(self, system):
        scene = self.scene = system.scene
        self.system = system
        dim = scene.dim
        self.motion_particles = np.array([p.particle for p in scene.ports if p.kind == MOTION], dtype=np.int64)
        self.motion_dofs = (self.motion_particles[:, None] * dim + np.arange(dim)).ravel()
        self.free = ~scene.prescribed
        springs = scene.springs
        pairs = np.zeros((0, 2), dtype=np.int64) if springs is None else springs.pairs
        prescribed_end = scene.prescribed[pairs]
        # contacts: each motion port, then the static anchors (every other prescribed particle), then the lines
        contact_of_particle = np.full(scene.n_particles, len(self.motion_particles), dtype=np.int64)
        contact_of_particle[self.motion_particles] = np.arange(len(self.motion_particles))
        crossing = prescribed_end[:, 0] != prescribed_end[:, 1]
        self.crossing = np.flatnonzero(crossing)
        # (the crossing spring's prescribed end, and which of its ends that is)
        self.prescribed_side = prescribed_end[self.crossing, 1].astype(np.int64)
        prescribed_particle = pairs[self.crossing, :][np.arange(self.crossing.size), self.prescribed_side]
        self.contact = contact_of_particle[prescribed_particle]
        n_contacts = len(self.motion_particles) + 2
        self.n_contacts = n_contacts
        lines = scene.penalty_lines
        self.lines_on_free = (np.zeros(0, dtype=np.int64) if lines is None
                              else np.flatnonzero(self.free[lines.particles]))
        self.stiffness = np.zeros(n_contacts)
        if springs is not None:
            np.add.at(self.stiffness, self.contact, springs.stiffness[self.crossing])
        if self.lines_on_free.size:
            self.stiffness[-1] = float(np.sum(lines.stiffness[self.lines_on_free]))
        # every spring end on a motion port's particle: (spring, which end, which port), for the springs'
        # force on the ports; those of springs whose other end is prescribed too (another port, an
        # anchor) are part of a reaction, though no part of the scene's momentum
        port_of_particle = np.full(scene.n_particles, -1, dtype=np.int64)
        port_of_particle[self.motion_particles] = np.arange(len(self.motion_particles))
        spring_index, end_index = np.nonzero(port_of_particle[pairs] >= 0)
        self.port_ends = (spring_index, end_index, port_of_particle[pairs[spring_index, end_index]])
        self.between_ends = prescribed_end[spring_index].all(axis=1)
        self.free_mass = scene.mass * self.free

    def contact_forces(self, state: SecondOrderState) -> np.ndarray:
        """The force each contact exerts on the free particles at ``state``, shape (contacts, dim)."""
        scene, dim = self.scene, self.scene.dim
        forces = np.zeros((self.n_contacts, dim))
        if self.crossing.size:
            on_ends = self.system.end_forces(state, self.crossing)  # (springs, 2, dim)
            on_free = on_ends[np.arange(self.crossing.size), 1 - self.prescribed_side]
            np.add.at(forces, self.contact, on_free)
        if self.lines_on_free.size:
            lines = scene.penalty_lines
            xs = state.x.reshape(scene.n_particles, dim)
            chosen = self.lines_on_free
            forces[-1] = penalty_line_forces(xs, lines.particles[chosen], lines.points[chosen],
                                             lines.directions[chosen], lines.stiffness[chosen]).force.sum(axis=0)
        return forces

    def port_forces(self, state: SecondOrderState, between_only: bool = False) -> np.ndarray:
        """The force the springs exert on each motion port's particle at ``state``, shape (m, dim)
        (``between_only``: of the springs whose both ends are prescribed)."""
        forces = np.zeros((self.motion_particles.size, self.scene.dim))
        springs, ends, ports = self.port_ends
        if between_only:
            springs, ends, ports = springs[self.between_ends], ends[self.between_ends], ports[self.between_ends]
        if springs.size:
            on_ends = self.system.end_forces(state, springs)
            np.add.at(forces, ports, on_ends[np.arange(springs.size), ends])
        return forces

    def contact_impulses(self, before: SecondOrderState, after: SecondOrderState, H: float, drag=None) -> np.ndarray:
        """The impulse each contact gave the free particles over the step from ``before`` to ``after``, shape
        (contacts, dim): the motion ports in order, then the anchors, then the penalty lines. Their sum is
        the momentum balance's, exactly; the split the trapezoidal rule's (see the module docstring)."""
        scene, dim = self.scene, self.scene.dim
        shape = (scene.n_particles, dim)
        momentum = self.free_mass @ (after.v - before.v).reshape(shape)
        known = np.zeros(dim)
        if scene.gravity is not None:
            known += H * float(np.sum(self.free_mass)) * scene.gravity
        if drag is not None and self.system.loaded_particles.size:
            known += H * np.reshape(drag, (-1, dim)).sum(axis=0)
        if scene.linear_damping:
            known -= scene.linear_damping * ((after.x - before.x).reshape(shape)[self.free]).sum(axis=0)
        total = momentum - known  # what the contacts gave the free particles
        quadrature = 0.5 * H * (self.contact_forces(before) + self.contact_forces(after))
        stiffness = self.stiffness.sum()
        # (no contact has a spring or line: nothing reaches the free particles but the loads)
        weights = self.stiffness / stiffness if stiffness > 0 else np.zeros(self.n_contacts)
        return quadrature + np.outer(weights, total - quadrature.sum(axis=0))

    def reactions(self, before: SecondOrderState, after: SecondOrderState, H: float, drag=None):
        """``(mean, end)``: the force the scene pulled each motion port's driver with, the mean over the
        step of ``H`` from ``before`` (the inputs already :func:`driven` into it) to ``after`` and at
        its end, shape (m, dim) each (see the module docstring)."""
        end = self.port_forces(after)
        m = self.motion_particles.size
        if not m:
            return end, end
        mean = -self.contact_impulses(before, after, H, drag)[:m] / H
        if self.between_ends.any():  # (springs whose both ends are prescribed: the trapezoidal rule)
            mean += 0.5 * (self.port_forces(before, between_only=True) + self.port_forces(after, between_only=True))
        return mean, end

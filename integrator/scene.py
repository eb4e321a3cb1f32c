"""Immutable configuration of a mass-spring system: particles, springs, penalty lines.

A :class:`Scene` holds what does not change during a run (masses, pinned
particles, springs, penalty lines, gravity, linear damping and the handle
particle); the changing state is :class:`integrator.state.SecondOrderState`,
and what is derived from a scene (sparsity pattern, caches) lives with
:class:`integrator.system.MassSpringSystem`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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

"""Built-in scenes and scenes from JSON files.

A scene spec is a built-in name -- ``particle_on_line``, ``chain:N``,
``cloth:W`` -- or a path to a JSON file in this format (SI units; a scalar
where a list is allowed means the same value for all)::

    {"particles": {"position": [[x, y, z], ...], "velocity": [[vx, vy, vz], ...],
                   "mass": [m, ...] | m, "pinned": [i, ...]},
     "springs": {"pairs": [[i, j], ...], "stiffness": [k, ...] | k,
                 "rest_length": [L, ...] | null, "damping": [c, ...] | c},
     "gravity": [gx, gy, gz], "handle": i}

``velocity``, ``pinned``, ``damping`` and ``gravity`` are optional;
``rest_length: null`` means the initial distances. Spring force
``k (|d| - L) d / |d|``, damping along the spring. A malformed file raises
:class:`SceneError` naming the field and the problem.

:func:`load_scene` returns a :class:`SceneSetup`: the immutable
:class:`~integrator.mass_spring.Scene` plus the initial positions and
velocities (state, kept apart from the scene).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .mass_spring import PenaltyLines, Scene, Springs

#: The stiffness of built-in scenes' springs and penalty line, N/m.
DEFAULT_STIFFNESS = 1000.0
#: Gravity of the built-in chain and cloth, m/s^2.
GRAVITY = (0.0, 0.0, -9.81)
#: Largest built-in chain / cloth (a cloth:W has W^2 particles).
MAX_CHAIN, MAX_CLOTH = 1_000_000, 1000


class SceneError(ValueError):
    """A scene spec or scene file that cannot be used; the message names the field."""


class SceneSetup(NamedTuple):
    """A scene and its initial state: positions and velocities, shape (n, 3)."""

    scene: Scene
    positions: np.ndarray
    velocities: np.ndarray
    name: str


def particle_on_line(stiffness: float = DEFAULT_STIFFNESS) -> SceneSetup:
    """The slides' particle, in 3-D: a penalty line along the x-axis, dragged directly."""
    scene = Scene(
        mass=np.ones(1), pinned=np.zeros(1, dtype=bool), dim=3,
        penalty_lines=PenaltyLines.create([0], [[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], [stiffness]),
        handle=0,
    )
    return SceneSetup(scene, np.zeros((1, 3)), np.zeros((1, 3)), "particle_on_line")


def chain(n: int, *, stiffness: float = DEFAULT_STIFFNESS, spacing: float = 0.1, total_mass: float = 1.0,
          rest_length: float | None = None, linear_damping: float = 0.0) -> SceneSetup:
    """``n`` masses hanging from a pinned end (particle 0) along -z, dragged at the free end.

    ``rest_length`` defaults to the spacing; 0 makes every spring linear in the
    positions (with ``linear_damping``, a linear time-invariant scene).
    """
    if not 2 <= n <= MAX_CHAIN:
        raise SceneError(f"chain:N needs 2 <= N <= {MAX_CHAIN}, got N = {n}")
    positions = np.zeros((n, 3))
    positions[:, 2] = -spacing * np.arange(n)
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    pinned = np.zeros(n, dtype=bool)
    pinned[0] = True
    scene = Scene(
        mass=np.full(n, total_mass / n), pinned=pinned, dim=3,
        springs=Springs.create(pairs, stiffness, spacing if rest_length is None else rest_length),
        gravity=np.array(GRAVITY), linear_damping=linear_damping, handle=n - 1,
    )
    return SceneSetup(scene, positions, np.zeros((n, 3)), f"chain:{n}")


def cloth(width: int, *, stiffness: float = DEFAULT_STIFFNESS, size: float = 1.0, total_mass: float = 1.0) -> SceneSetup:
    """A ``width x width`` grid in the x-y plane with structural, shear and bend springs.

    Two corners of one edge are pinned, gravity pulls along -z, and the
    dragging force acts on a free corner. Shear springs get the structural
    stiffness, bend springs (two apart) a tenth of it.
    """
    if not 2 <= width <= MAX_CLOTH:
        raise SceneError(f"cloth:W needs 2 <= W <= {MAX_CLOTH}, got W = {width}")
    spacing = size / (width - 1)
    index = np.arange(width * width).reshape(width, width)  # index[row, column]
    rows, columns = np.divmod(np.arange(width * width), width)
    positions = np.stack([columns * spacing, rows * spacing, np.zeros(width * width)], axis=1)

    def pairs(a, b):
        return np.stack([a.ravel(), b.ravel()], axis=1)

    structural = np.concatenate([pairs(index[:, :-1], index[:, 1:]), pairs(index[:-1, :], index[1:, :])])
    shear = np.concatenate([pairs(index[:-1, :-1], index[1:, 1:]), pairs(index[:-1, 1:], index[1:, :-1])])
    bend = np.concatenate([pairs(index[:, :-2], index[:, 2:]), pairs(index[:-2, :], index[2:, :])])
    all_pairs = np.concatenate([structural, shear, bend])
    spring_stiffness = np.concatenate([np.full(len(structural) + len(shear), stiffness), np.full(len(bend), 0.1 * stiffness)])
    rest = np.linalg.norm(positions[all_pairs[:, 0]] - positions[all_pairs[:, 1]], axis=1)
    pinned = np.zeros(width * width, dtype=bool)
    pinned[[index[-1, 0], index[-1, -1]]] = True  # the two corners of the far edge
    scene = Scene(
        mass=np.full(width * width, total_mass / width**2), pinned=pinned, dim=3,
        springs=Springs.create(all_pairs, spring_stiffness, rest), gravity=np.array(GRAVITY), handle=int(index[0, -1]),
    )
    return SceneSetup(scene, positions, np.zeros_like(positions), f"cloth:{width}")


def _count(spec: str, prefix: str) -> int:
    text = spec[len(prefix):]
    if not text.isdigit():
        raise SceneError(f"scene {spec!r}: the count after {prefix!r} must be a positive integer")
    return int(text)


def load_scene(spec: str) -> SceneSetup:
    """A built-in scene by name, or a scene from a JSON file (see the module docstring)."""
    if not isinstance(spec, str) or not spec:
        raise SceneError(f"`scene` must be a built-in name (particle_on_line, chain:N, cloth:W) or a file path, got {spec!r}")
    if spec == "particle_on_line":
        return particle_on_line()
    if spec.startswith("chain:"):
        return chain(_count(spec, "chain:"))
    if spec.startswith("cloth:"):
        return cloth(_count(spec, "cloth:"))
    path = Path(spec)
    if not path.is_file():
        raise SceneError(f"scene {spec!r} is neither a built-in scene (particle_on_line, chain:N, cloth:W) nor a file")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise SceneError(f"scene file {spec!r} is not readable JSON: {error}") from None
    return scene_from_dict(data, name=str(path))


def _field(data: dict, key: str, where: str, *, required: bool = True, default=None):
    if not isinstance(data, dict):
        raise SceneError(f"`{where}` must be an object, got {type(data).__name__}")
    if key not in data:
        if required:
            raise SceneError(f"`{where}.{key}` is missing")
        return default
    return data[key]


def _numbers(value, shape, field: str) -> np.ndarray:
    """``value`` as a float array of ``shape``; a scalar fills it."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SceneError(f"`{field}` must contain numbers, got {value!r:.80}") from None
    if array.ndim == 0:
        array = np.full(shape, float(array))
    if array.shape != shape:
        raise SceneError(f"`{field}` must have shape {list(shape)}, got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise SceneError(f"`{field}` must be finite")
    return array


def _indices(value, n: int, field: str, shape=None) -> np.ndarray:
    array = np.asarray(value)
    if array.size == 0:
        return np.zeros(shape if shape else (0,), dtype=np.int64)
    if array.dtype.kind not in "iu" or (shape is not None and array.shape[1:] != shape[1:]) or array.ndim != (len(shape) if shape else 1):
        raise SceneError(f"`{field}` must be {'a list of [i, j] pairs' if shape else 'a list'} of particle indices, got {value!r:.80}")
    if array.min() < 0 or array.max() >= n:
        raise SceneError(f"`{field}` must index particles 0..{n - 1}, got {int(array.min())}..{int(array.max())}")
    return array.astype(np.int64)


def scene_from_dict(data: dict, *, name: str = "scene") -> SceneSetup:
    """A scene from the JSON format's dict; raises SceneError naming the field."""
    particles = _field(data, "particles", "scene")
    positions = np.asarray(_field(particles, "position", "particles"), dtype=object)
    if positions.ndim != 2 or positions.shape[0] == 0 or positions.shape[1] != 3:
        raise SceneError(f"`particles.position` must be a non-empty list of [x, y, z], got {particles['position']!r:.80}")
    n = positions.shape[0]
    positions = _numbers(particles["position"], (n, 3), "particles.position")
    velocities = _numbers(_field(particles, "velocity", "particles", required=False, default=0.0), (n, 3), "particles.velocity")
    mass = _numbers(_field(particles, "mass", "particles"), (n,), "particles.mass")
    pinned = np.zeros(n, dtype=bool)
    pinned[_indices(_field(particles, "pinned", "particles", required=False, default=[]), n, "particles.pinned")] = True
    if np.any(mass[~pinned] <= 0):
        raise SceneError(f"`particles.mass` must be positive for free particles, got {float(mass[~pinned].min())!r}")

    springs = None
    spring_data = _field(data, "springs", "scene", required=False)
    if spring_data is not None:
        pairs = _indices(_field(spring_data, "pairs", "springs"), n, "springs.pairs", shape=(0, 2))
        s = pairs.shape[0]
        if s and np.any(pairs[:, 0] == pairs[:, 1]):
            raise SceneError("`springs.pairs` must join two different particles")
        stiffness = _numbers(_field(spring_data, "stiffness", "springs"), (s,), "springs.stiffness")
        rest = _field(spring_data, "rest_length", "springs")
        rest = (np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1) if rest is None
                else _numbers(rest, (s,), "springs.rest_length"))
        damping = _numbers(_field(spring_data, "damping", "springs", required=False, default=0.0), (s,), "springs.damping")
        for field, values in (("stiffness", stiffness), ("rest_length", rest), ("damping", damping)):
            if s and values.min() < 0:
                raise SceneError(f"`springs.{field}` must be non-negative, got {float(values.min())!r}")
        springs = Springs.create(pairs, stiffness, rest, damping)

    gravity = _field(data, "gravity", "scene", required=False)
    gravity = None if gravity is None else _numbers(gravity, (3,), "gravity")
    handle = _field(data, "handle", "scene")
    if isinstance(handle, bool) or not isinstance(handle, int) or not 0 <= handle < n:
        raise SceneError(f"`handle` must be a particle index 0..{n - 1}, got {handle!r}")
    unknown = set(data) - {"particles", "springs", "gravity", "handle"}
    if unknown:
        raise SceneError(f"unknown scene field(s): {', '.join(sorted(unknown))}")
    scene = Scene(mass=mass, pinned=pinned, dim=3, springs=springs, gravity=gravity, handle=handle)
    return SceneSetup(scene, positions, velocities, name)


def with_spring_stiffness(setup: SceneSetup, k: float, damping: float | None = None) -> SceneSetup:
    """The same scene with every spring's (and penalty line's) stiffness set to ``k`` (0: keep them),
    and every spring's damping set to ``damping`` (None: keep them)."""
    scene = setup.scene
    springs, lines = scene.springs, scene.penalty_lines
    if springs is not None and (k > 0 or damping is not None):
        springs = Springs.create(springs.pairs, k if k > 0 else springs.stiffness, springs.rest_length,
                                 springs.damping if damping is None else damping)
    if lines is not None and k > 0:
        lines = PenaltyLines.create(lines.particles, lines.points, lines.directions, k)
    if springs is scene.springs and lines is scene.penalty_lines:
        return setup
    new_scene = Scene(mass=scene.mass, pinned=scene.pinned, dim=scene.dim, springs=springs, penalty_lines=lines,
                      gravity=scene.gravity, linear_damping=scene.linear_damping, handle=scene.handle)
    return setup._replace(scene=new_scene)


def max_strain(scene: Scene, positions: np.ndarray) -> float:
    """Largest ``| |d| - L | / L`` over springs with positive rest length (0 without springs)."""
    springs = scene.springs
    if springs is None or not springs.pairs.size:
        return 0.0
    positive = springs.rest_length > 0
    if not np.any(positive):
        return 0.0
    pairs = springs.pairs[positive]
    length = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    rest = springs.rest_length[positive]
    return float(np.max(np.abs(length - rest) / rest)) if math.isfinite(length.sum()) else math.inf

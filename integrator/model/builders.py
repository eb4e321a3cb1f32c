"""Built-in scenes and scenes from JSON files.

A scene spec is a built-in name -- ``particle_on_line``, ``chain:N``,
``cloth:W`` -- or a path to a JSON file in this format (SI units; a scalar
where a list is allowed means the same value for all)::

    {"particles": {"position": [[x, y, z], ...], "velocity": [[vx, vy, vz], ...],
                   "mass": [m, ...] | m, "pinned": [i, ...]},
     "springs": {"pairs": [[i, j], ...], "stiffness": [k, ...] | k,
                 "rest_length": [L, ...] | null, "damping": [c, ...] | c},
     "gravity": [gx, gy, gz], "handle": i,
     "ports": [{"name": "top", "particle": i, "drive": "motion" | "force"}, ...],
     "probes": [{"name": "mid", "particle": i}, ...]}

``velocity``, ``pinned``, ``damping``, ``gravity``, ``ports`` and ``probes`` are optional;
``handle`` too where ports or probes are given (it must then be a force port's particle);
``rest_length: null`` means the initial distances. Spring force
``k (|d| - L) d / |d|``, damping along the spring. A malformed file raises
:class:`SceneError` naming the field and the problem; the values are checked
by the scene's constructors (:mod:`integrator.model.scene`), by the same rules as
the built-in scenes here and any scene made in code.

:func:`load_scene` returns a :class:`SceneSetup`: the immutable
:class:`~integrator.model.scene.Scene` plus the initial positions and
velocities (state, kept apart from the scene).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import SceneError
from .scene import PROBE, PenaltyLines, Port, Scene, Springs, index_array, particle_index, real_array

#: The stiffness of built-in scenes' springs and penalty line, N/m.
DEFAULT_STIFFNESS = 1000.0
#: Gravity of the built-in chain and cloth, m/s^2.
GRAVITY = (0.0, 0.0, -9.81)
#: A scene's memory need is estimated from its size before anything of it is
#: built: a base plus so much per particle and per spring. Measured here as the
#: peak-RSS growth of building MassSpring and taking one step (chain:10^4 ... 568 628:
#: 140-2150 MB, 3.3-3.8 kB per particle-and-spring, growing with size; cloth:50 ...
#: 300: 142-1729 MB, about 0.3 kB per particle and 3 kB per spring, the CG matrix
#: and its AMG hierarchy included); the constants bound every measurement from above.
MEMORY_BASE_BYTES = 150 * 2**20
MEMORY_PER_PARTICLE_BYTES = 512
MEMORY_PER_SPRING_BYTES = 3584
#: The default limit of that estimate (the MassSpring parameter ``max_memory``
#: raises it), well under this machine's 24 GB.
DEFAULT_MAX_MEMORY_BYTES = 2 * 2**30


def estimated_memory(particles: int, springs: int) -> int:
    """Bytes a scene of ``particles`` and ``springs`` needs (see MEMORY_BASE_BYTES)."""
    return MEMORY_BASE_BYTES + MEMORY_PER_PARTICLE_BYTES * particles + MEMORY_PER_SPRING_BYTES * springs


def physical_memory() -> float:
    """The memory this process can have, bytes: the machine's, or less under an address-space limit
    (``ulimit -v``, a study worker's cap); inf where the system does not say."""
    try:
        memory = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not POSIX
        memory = math.inf
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            memory = min(memory, float(soft))
    except (ImportError, ValueError, OSError):  # pragma: no cover - not POSIX
        pass
    return memory


def check_memory(scene: str, particles: int, springs: int, max_memory: float) -> None:
    """SceneError naming ``scene``, the estimate and the limit when the scene would need more, or more than
    this machine has (a ``max_memory`` of 1e308 MB is no reason to start what cannot finish)."""
    need = estimated_memory(particles, springs)
    machine = physical_memory()
    if need > machine and need <= max_memory:
        raise SceneError(f"`scene` = {scene!r} ({particles} particles, {springs} springs) would need about "
                         f"{_megabytes(need, machine)} MiB, more than this process can have "
                         f"({machine / 2**20:.0f} MiB, the machine's memory or the process's limit); use a smaller "
                         "scene")
    if need > max_memory:
        raise SceneError(f"`scene` = {scene!r} ({particles} particles, {springs} springs) would need about "
                         f"{_megabytes(need, max_memory)} MiB, more than the limit of {max_memory / 2**20:g} MiB; use a "
                         "smaller scene or raise `max_memory`")


def _megabytes(need: float, limit: float) -> str:
    """``need`` in MiB, with as many decimals as it takes to read above ``limit`` (2048.0005, not 2048)."""
    for decimals in range(7):
        text = f"{need / 2**20:.{decimals}f}"
        if float(text) * 2**20 > limit:
            return text
    return f"{need / 2**20:.7g}"


def cloth_springs(width: int) -> int:
    """Springs of cloth:W: structural, shear and bend."""
    return 2 * width * (width - 1) + 2 * (width - 1) ** 2 + 2 * width * max(width - 2, 0)


def _largest(fits) -> int:
    """The largest n >= 2 with fits(n) (fits is monotone), by bisection."""
    low, high = 2, 2
    while fits(high):
        low, high = high, 2 * high
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (middle, high) if fits(middle) else (low, middle)
    return low


#: Largest built-in chain / cloth under the default memory limit (a cloth:W has W^2 particles).
MAX_CHAIN = _largest(lambda n: estimated_memory(n, n - 1) <= DEFAULT_MAX_MEMORY_BYTES)
MAX_CLOTH = _largest(lambda w: estimated_memory(w * w, cloth_springs(w)) <= DEFAULT_MAX_MEMORY_BYTES)


#: A scene file larger than this is refused before it is read (a cloth:300 file
#: of 90 000 particles and 180 000 springs is about 9 MB).
MAX_SCENE_FILE_BYTES = 64 * 2**20
#: The fields of each object of the format.
SCENE_FIELDS = {
    "scene": ("particles", "springs", "gravity", "handle", "ports", "probes"),
    "ports": ("name", "particle", "drive"),
    "probes": ("name", "particle"),
    "particles": ("position", "velocity", "mass", "pinned"),
    "springs": ("pairs", "stiffness", "rest_length", "damping"),
}


class SceneSetup(NamedTuple):
    """A scene and its initial state: positions and velocities, shape (n, 3)."""

    scene: Scene
    positions: np.ndarray
    velocities: np.ndarray
    name: str


def particle_on_line_scene(*, k: float, m: float = 1.0, c: float = 0.0, dim: int = 2) -> Scene:
    """One particle on the penalty line along the x-axis through the origin (the slides' example), dragged directly.

    In the plane (``dim = 2``, the ParticleOnLine FMU's form)
    ``m x'' = [fx, fy] + [0, -k y] - c v``; in 3-D the line pulls ``y`` and
    ``z`` back alike.
    """
    origin, along_x = np.zeros(dim), np.eye(dim)[0]
    return Scene(
        mass=np.array([float(m)]),
        pinned=np.array([False]),
        dim=dim,
        penalty_lines=PenaltyLines.create([0], [origin], [along_x], [k]),
        linear_damping=float(c),
        handle=0,
    )


def particle_on_line(stiffness: float = DEFAULT_STIFFNESS) -> SceneSetup:
    """The built-in ``particle_on_line``: :func:`particle_on_line_scene` in 3-D (unit mass), at rest at the origin."""
    scene = particle_on_line_scene(k=stiffness, dim=3)
    return SceneSetup(scene, np.zeros((1, 3)), np.zeros((1, 3)), "particle_on_line")


def chain(n: int, *, stiffness: float = DEFAULT_STIFFNESS, spacing: float = 0.1, total_mass: float = 1.0,
          rest_length: float | None = None, linear_damping: float = 0.0) -> SceneSetup:
    """``n`` masses hanging from a pinned end (particle 0) along -z, dragged at the free end.

    ``rest_length`` defaults to the spacing; 0 makes every spring linear in the
    positions (with ``linear_damping``, a linear time-invariant scene).
    """
    if n < 2:
        raise SceneError(f"chain:N needs N >= 2, got N = {n}")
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


def hanging_chain(n: int, *, stiffness: float = DEFAULT_STIFFNESS, damping: float = 0.0, spacing: float = 0.1,
                  total_mass: float = 1.0) -> SceneSetup:
    """:func:`chain` with springs damped along themselves (``damping``, N s/m), hanging at rest: in its static
    equilibrium under gravity, each spring stretched by the weight of the particles below it.

    The scene of a stiff chain whose motion, once dragged, is a slow swing:
    the stiffness only holds the springs' lengths.
    """
    setup = chain(n, stiffness=stiffness, spacing=spacing, total_mass=total_mass)
    scene = setup.scene
    springs = Springs.create(scene.springs.pairs, stiffness, spacing, damping)
    weight = total_mass / n * abs(GRAVITY[2])
    stretched = spacing + weight * (n - 1 - np.arange(n - 1)) / stiffness  # spring i carries n - 1 - i particles
    positions = np.zeros((n, 3))
    positions[1:, 2] = -np.cumsum(stretched)
    hanging = dataclasses.replace(scene, springs=springs)
    return SceneSetup(hanging, positions, np.zeros((n, 3)), f"hanging chain of {n}")


def cloth(width: int, *, stiffness: float = DEFAULT_STIFFNESS, size: float = 1.0, total_mass: float = 1.0) -> SceneSetup:
    """A ``width x width`` grid in the x-y plane with structural, shear and bend springs.

    Two corners of one edge are pinned, gravity pulls along -z, and the
    dragging force acts on a free corner. Shear springs get the structural
    stiffness, bend springs (two apart) a tenth of it.
    """
    if width < 2:
        raise SceneError(f"cloth:W needs W >= 2, got W = {width}")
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


#: Digits a scene's count may have: more is past any memory (and past the 4300 digits int() reads)
MAX_COUNT_DIGITS = 12


def _count(spec: str, prefix: str) -> int:
    text = spec[len(prefix):]
    if not (text.isascii() and text.isdigit()):  # not '²': a digit to isdigit(), not to int()
        raise SceneError(f"scene {_shown(spec)}: the count after {prefix!r} must be a positive integer")
    if len(text) > MAX_COUNT_DIGITS:
        raise SceneError(f"scene {_shown(spec)}: the count after {prefix!r} has {len(text)} digits, more than the "
                         f"{MAX_COUNT_DIGITS} of any scene that fits in memory")
    return int(text)


def _shown(spec: str, limit: int = 80) -> str:
    """``spec`` quoted for a message, its middle left out when it is long."""
    return repr(spec) if len(spec) <= limit else f"{spec[:limit // 2]!r}...{spec[-10:]!r} ({len(spec)} characters)"


def load_scene(spec: str, *, max_memory: float = DEFAULT_MAX_MEMORY_BYTES) -> SceneSetup:
    """A built-in scene by name, or a scene from a JSON file (see the module docstring).

    A scene whose estimated memory need (:func:`estimated_memory`) exceeds
    ``max_memory`` bytes is refused before it is built.
    """
    if not isinstance(spec, str) or not spec:
        raise SceneError(f"`scene` must be a built-in name (particle_on_line, chain:N, cloth:W) or a file path, got {spec!r}")
    if spec == "particle_on_line":
        return particle_on_line()
    if spec.startswith("chain:"):
        n = _count(spec, "chain:")
        check_memory(spec, n, max(n - 1, 0), max_memory)
        return chain(n)
    if spec.startswith("cloth:"):
        width = _count(spec, "cloth:")
        check_memory(spec, width * width, cloth_springs(width), max_memory)
        return cloth(width)
    path = Path(spec)
    try:
        is_file = path.is_file()
        size = path.stat().st_size if is_file else 0
    except (OSError, ValueError) as error:  # a name too long for the file system, a NUL byte
        raise SceneError(f"scene {_shown(spec)} is neither a built-in scene (particle_on_line, chain:N, cloth:W) nor "
                         f"a file the system can open: {getattr(error, 'strerror', None) or error}") from None
    if not is_file:
        raise SceneError(f"scene {_shown(spec)} is neither a built-in scene (particle_on_line, chain:N, cloth:W) nor "
                         "a file")
    if size > MAX_SCENE_FILE_BYTES:
        raise SceneError(f"scene file {spec!r} has {size} bytes, more than the {MAX_SCENE_FILE_BYTES} a scene file may have")
    try:
        data = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant,
                          object_pairs_hook=_without_duplicate_keys)
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise SceneError(f"scene file {spec!r} is not readable JSON: {error}") from None
    except RecursionError:  # the parser recurses once per level; the format needs 4
        raise SceneError(f"scene file {spec!r} nests lists or objects too deeply (the format needs 4 levels)") from None
    return scene_from_dict(data, name=str(path), max_memory=max_memory)


def _without_duplicate_keys(pairs: list) -> dict:
    """A JSON object, refused when it names a key twice (json keeps the last silently, issue 26)."""
    seen = set()
    for key, _ in pairs:
        if key in seen:
            raise ValueError(f"the key {key!r} appears twice in one object")
        seen.add(key)
    return dict(pairs)


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number of the scene format")


def _check_fields(data, where: str) -> dict:
    """``data`` as an object of the format's ``where`` with only its fields; SceneError naming a stray one."""
    if not isinstance(data, dict):
        raise SceneError(f"`{where}` must be an object, got {type(data).__name__}")
    valid = SCENE_FIELDS[where]
    unknown = sorted(set(data) - set(valid))
    if unknown:
        prefix = "" if where == "scene" else f"{where}."
        raise SceneError(f"unknown scene field(s) {', '.join(f'`{prefix}{name}`' for name in unknown)}; "
                         f"valid{' in `' + where + '`' if prefix else ''}: {', '.join(valid)}")
    return data


def _field(data: dict, key: str, where: str, *, required: bool = True, default=None):
    if not isinstance(data, dict):
        raise SceneError(f"`{where}` must be an object, got {type(data).__name__}")
    if key not in data:
        if required:
            raise SceneError(f"`{where}.{key}` is missing")
        return default
    return data[key]


def _initial_distances(positions: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``rest_length: null``: each spring's length at the initial positions; SceneError where that overflows."""
    with np.errstate(over="ignore", invalid="ignore"):
        rest = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    if not np.all(np.isfinite(rest)):
        raise SceneError("`springs.rest_length` = null: the initial distances overflow (positions as far apart "
                         f"as {float(np.abs(positions).max()):g} m); give the rest lengths or smaller positions")
    return rest


def scene_from_dict(data: dict, *, name: str = "scene", max_memory: float = DEFAULT_MAX_MEMORY_BYTES) -> SceneSetup:
    """A scene from the JSON format's dict; raises SceneError naming the field (or the memory need).

    Only what is the format's own is checked here: its objects and their
    fields, the positions (which fix the particle count), pinned particles
    given as indices, ``rest_length: null``, the memory need and that a
    handle is given. The values themselves go to the scene's constructors
    (:mod:`integrator.model.scene`), which check them as they check every scene.
    """
    _check_fields(data, "scene")
    particles = _check_fields(_field(data, "particles", "scene"), "particles")
    raw_positions = _field(particles, "position", "particles")
    if not isinstance(raw_positions, list) or not raw_positions:
        raise SceneError(f"`particles.position` must be a non-empty list of [x, y, z], got {raw_positions!r:.80}")
    n = len(raw_positions)
    positions = real_array(raw_positions, (n, 3), "particles.position")
    velocities = real_array(_field(particles, "velocity", "particles", required=False, default=0.0), (n, 3),
                            "particles.velocity")
    pinned = np.zeros(n, dtype=bool)
    pinned[index_array(_field(particles, "pinned", "particles", required=False, default=[]), "particles.pinned",
                       n=n)] = True

    springs = None
    spring_data = _field(data, "springs", "scene", required=False)
    if spring_data is None:
        check_memory(name, n, 0, max_memory)
    else:
        _check_fields(spring_data, "springs")
        # the indices are checked before anything is built on them: the memory need, the initial distances
        pairs = index_array(_field(spring_data, "pairs", "springs"), "springs.pairs", n=n, pairs=True)
        check_memory(name, n, pairs.shape[0], max_memory)
        rest = _field(spring_data, "rest_length", "springs")
        springs = Springs.create(pairs, _field(spring_data, "stiffness", "springs"),
                                 _initial_distances(positions, pairs) if rest is None else rest,
                                 _field(spring_data, "damping", "springs", required=False, default=0.0))

    ports = _ports(data)
    # the format requires a handle where it has no ports (the MassSpring FMU drags it); a Scene may have none
    handle = _field(data, "handle", "scene", required=not ports)
    handle = None if handle is None else particle_index(handle, n, "handle")
    scene = Scene(mass=_field(particles, "mass", "particles"), pinned=pinned, dim=3, springs=springs,
                  gravity=_field(data, "gravity", "scene", required=False), handle=handle, ports=ports)
    return SceneSetup(scene, positions, velocities, name)


def _ports(data: dict) -> tuple:
    """The format's ``ports`` and ``probes`` as :class:`Port` s (the scene checks their particles)."""
    ports = []
    for key in ("ports", "probes"):
        listed = _field(data, key, "scene", required=False, default=[])
        if not isinstance(listed, list):
            raise SceneError(f"`{key}` must be a list of objects, got {listed!r:.80}")
        for entry in listed:
            _check_fields(entry, key)
            drive = _field(entry, "drive", key) if key == "ports" else PROBE
            ports.append(Port(_field(entry, "name", key), _field(entry, "particle", key), drive))
    return tuple(ports)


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
    new_scene = dataclasses.replace(scene, springs=springs, penalty_lines=lines)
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

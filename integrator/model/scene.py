"""Immutable configuration of a mass-spring system: particles, springs, penalty lines, and their checks.

A :class:`Scene` holds what does not change during a run (masses, pinned
particles, springs, penalty lines, gravity, linear damping and the handle
particle); the changing state is :class:`integrator.model.state.SecondOrderState`,
and what is derived from a scene (sparsity pattern, caches) lives with
:class:`integrator.model.system.MassSpringSystem`.

Every way a scene is made -- the built-in builders of :mod:`integrator.model.builders`,
a JSON scene file, a caller's own -- ends in these constructors, and they
check every field with the few checkers below (:func:`real_array`,
:func:`index_array`, :func:`particle_index`): one set of rules, and one
:class:`~integrator.errors.SceneError` message per rule, naming the field as
the scene format does (``particles.mass``, ``springs.stiffness``, ...) and the
value. The constructors take numbers, lists or arrays and store float or int
arrays of the checked shapes.
"""

from __future__ import annotations

import numbers
import re
from dataclasses import dataclass

import numpy as np

from ..errors import SceneError


def _is_real(value) -> bool:
    """A real number, not a bool (JSON's ``true`` would otherwise pass as 1)."""
    # the exact-type test first: a scene file's million numbers are plain floats and ints,
    # and the abstract-class test costs several times more
    return type(value) in (float, int) or (isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)))


def _is_index(value) -> bool:
    return type(value) is int or (isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_)))


def _check_real_structure(value, shape: tuple[int, ...], field: str) -> None:
    """Refuse ``value`` unless it is one real number or nests lists/arrays of real numbers to exactly ``shape``.

    Walked before numpy sees the value: numpy would turn ``[True, 1]`` into
    numbers and ragged lists into an error that names no field.
    """
    if _is_real(value) or (isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"):
        return
    if not shape:
        raise SceneError(f"`{field}` must be a number, got {value!r:.80}")
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != shape[0]:
        raise SceneError(f"`{field}` must have shape {list(shape)} (or be one number), got {value!r:.80}")
    stack = [(value, 0)]
    while stack:  # iterative: the depth is bounded by shape, not by the value
        item, level = stack.pop()
        if isinstance(item, np.ndarray):
            if item.shape != shape[level:]:
                raise SceneError(f"`{field}` must have shape {list(shape)}, got an array of shape "
                                 f"{list(item.shape)} at depth {level}")
            if item.dtype.kind not in "iuf":
                raise SceneError(f"`{field}` must contain numbers, got an array of {item.dtype}")
        elif level == len(shape):
            if not _is_real(item):
                raise SceneError(f"`{field}` must contain numbers, got {item!r:.80}")
        elif not isinstance(item, (list, tuple)) or len(item) != shape[level]:
            raise SceneError(f"`{field}` must have shape {list(shape)}, got {item!r:.80} at depth {level}")
        else:
            stack.extend((element, level + 1) for element in item)


def real_array(value, shape: tuple[int, ...], field: str, *, non_negative: bool = False) -> np.ndarray:
    """``value`` as a new finite float array of ``shape``; one number fills it.

    Parameters
    ----------
    value : number, or nested lists or an array of exactly ``shape``
    shape : tuple of int
    field : str
        The name the error gives (the scene format's, e.g. ``"springs.stiffness"``).
    non_negative : bool
        Refuse negative values too.

    Raises
    ------
    SceneError
        Naming ``field``: a wrong shape, something not a number (a bool is
        not one), a number too large for a float, a non-finite or (with
        ``non_negative``) negative value.
    """
    _check_real_structure(value, shape, field)
    try:
        array = np.array(value, dtype=float)
    except OverflowError:  # a JSON integer such as 10**400
        raise SceneError(f"`{field}` has a number too large for a float: {value!r:.80}") from None
    if array.ndim == 0:
        array = np.full(shape, float(array))
    finite = np.isfinite(array)
    if not np.all(finite):
        raise SceneError(f"`{field}` must be finite, got {float(array[~finite].flat[0])!r}")
    if non_negative and array.size and array.min() < 0:
        raise SceneError(f"`{field}` must be non-negative, got {float(array.min())!r}")
    return array


def index_array(value, field: str, *, n: int | None = None, pairs: bool = False) -> np.ndarray:
    """``value`` -- a list or int array of particle indices -- as an int64 array, shape (m,).

    ``pairs``: a list of ``[i, j]`` pairs of them, shape (m, 2). With ``n``,
    every index must lie in ``0..n-1``.

    Raises
    ------
    SceneError
        Naming ``field``: not a list of indices (or of pairs of them; a bool
        is not an index), or an index outside ``0..n-1``.
    """
    kind = "a list of [i, j] pairs of particle indices" if pairs else "a list of particle indices"
    width = (2,) if pairs else ()
    if isinstance(value, np.ndarray):
        well_formed = value.size == 0 or (value.dtype.kind in "iu" and value.ndim == 1 + len(width)
                                          and value.shape[1:] == width)
    elif isinstance(value, (list, tuple)):
        well_formed = all(
            isinstance(item, (list, tuple, np.ndarray)) and len(item) == 2 and all(_is_index(i) for i in item)
            if pairs else _is_index(item) for item in value)
    else:
        well_formed = False
    if not well_formed:
        raise SceneError(f"`{field}` must be {kind}, got {value!r:.80}")
    particles = "particles" if n is None else f"particles 0..{n - 1}"
    try:
        array = np.asarray(value, dtype=np.int64).reshape((-1, *width))
    except OverflowError:  # a JSON integer beyond int64
        raise SceneError(f"`{field}` must index {particles}, got {value!r:.80}") from None
    if n is not None and array.size and (array.min() < 0 or array.max() >= n):
        raise SceneError(f"`{field}` must index {particles}, got {int(array.min())}..{int(array.max())}")
    return array


def particle_index(value, n: int, field: str) -> int:
    """``value`` as the index of one of ``n`` particles; SceneError naming ``field`` otherwise."""
    if not (_is_index(value) and 0 <= value < n):
        raise SceneError(f"`{field}` must be a particle index 0..{n - 1}, got {value!r:.80}")
    return int(value)


def _check_spread(stiffness: np.ndarray) -> None:
    """SceneError naming the stiffest and the softest spring when they are further apart than
    :data:`STIFFNESS_SPREAD_LIMIT`."""
    positive = np.flatnonzero(stiffness > 0)
    if positive.size < 2:
        return
    stiffest = int(positive[np.argmax(stiffness[positive])])
    softest = int(positive[np.argmin(stiffness[positive])])
    ratio = stiffness[stiffest] / stiffness[softest]
    if ratio > STIFFNESS_SPREAD_LIMIT:
        raise SceneError(f"`springs.stiffness` spans more than double precision carries: spring {stiffest} has "
                         f"{stiffness[stiffest]:g} N/m and spring {softest} {stiffness[softest]:g} N/m, a ratio of "
                         f"{ratio:.3g}, more than {STIFFNESS_SPREAD_LIMIT:g}; make the stiff springs rigid links of "
                         "a coarser scene, or the soft ones stiffer")


def _set(instance, **fields) -> None:
    """Store checked values on a frozen dataclass: its fields are set once, in ``__post_init__``."""
    for name, value in fields.items():
        object.__setattr__(instance, name, value)


#: The largest ratio of the stiffest to the softest (non-zero) spring of a scene. Double precision
#: carries about 16 digits, and a stiff spring's length is known to about 1e-16 of itself: on a
#: hanging chain of springs [1, K, 1] N/m (issue 26), the handle and the soft springs' strain were
#: right to 1e-6 and 0.2% at K = 1e20, 17% off at 1e22, 2 cm and 3.7x off at 1e26; at 1e150 a step
#: returned a wrong state with OK. Beyond it a scene's answer is its round-off.
STIFFNESS_SPREAD_LIMIT = 1e20
#: The shortest positive rest length, m: a spring's strain is measured against its rest length, and one of
#: 5e-324 m (a denormal) made every strain infinite; at this one a spring stretched to 1e200 m has a finite
#: strain. (A rest length of 0, a spring that pulls its ends together, has no strain and stays allowed.)
MIN_REST_LENGTH = 1e-100


@dataclass(frozen=True)
class Springs:
    """Springs between particle pairs; checked at construction.

    Attributes
    ----------
    pairs : ndarray of int, shape (s, 2)
        The two particles of each spring (two different ones).
    stiffness, rest_length, damping : ndarray, shape (s,)
        N/m, m, N s/m, non-negative; one number stands for every spring.
    """

    pairs: np.ndarray
    stiffness: np.ndarray
    rest_length: np.ndarray
    damping: np.ndarray = 0.0

    def __post_init__(self):
        pairs = index_array(self.pairs, "springs.pairs", pairs=True)
        joined_to_itself = np.flatnonzero(pairs[:, 0] == pairs[:, 1])
        if joined_to_itself.size:
            spring = int(joined_to_itself[0])
            raise SceneError(f"`springs.pairs` must join two different particles, got {pairs[spring].tolist()} "
                             f"(spring {spring})")
        s = pairs.shape[0]
        _set(self, pairs=pairs, **{name: real_array(getattr(self, name), (s,), f"springs.{name}", non_negative=True)
                                   for name in ("stiffness", "rest_length", "damping")})
        _check_spread(self.stiffness)
        too_short = np.flatnonzero((self.rest_length > 0) & (self.rest_length < MIN_REST_LENGTH))
        if too_short.size:
            spring = int(too_short[0])
            raise SceneError(f"`springs.rest_length` must be 0 or at least {MIN_REST_LENGTH:g} m (strains are measured "
                             f"against it), got {float(self.rest_length[spring])!r} (spring {spring})")

    @classmethod
    def create(cls, pairs, stiffness, rest_length, damping=0.0) -> "Springs":
        """The same as the constructor, by the name the builders have always called."""
        return cls(pairs, stiffness, rest_length, damping)


@dataclass(frozen=True)
class PenaltyLines:
    """Penalty forces pulling particles onto lines (see :func:`forces.penalty_line_forces`); checked at construction.

    Attributes
    ----------
    particles : ndarray of int, shape (q,)
        The particle each line pulls.
    points : ndarray, shape (q, dim)
        A point of each line, m.
    directions : ndarray, shape (q, dim)
        Each line's direction, stored as a unit vector (given: any non-zero vector).
    stiffness : ndarray, shape (q,)
        N/m, non-negative.
    """

    particles: np.ndarray
    points: np.ndarray
    directions: np.ndarray
    stiffness: np.ndarray

    def __post_init__(self):
        particles = index_array(self.particles, "penalty_lines.particles")
        q = particles.shape[0]
        try:
            dim = np.shape(self.points)[-1]
        except (ValueError, IndexError):  # ragged, or a bare number
            raise SceneError(f"`penalty_lines.points` must have shape [{q}, dim], got {self.points!r:.80}") from None
        points = real_array(self.points, (q, dim), "penalty_lines.points")
        directions = real_array(self.directions, (q, dim), "penalty_lines.directions")
        norms = np.linalg.norm(directions, axis=1)
        if np.any(norms == 0):
            raise SceneError(f"`penalty_lines.directions` must be non-zero vectors, got a zero one for line "
                             f"{int(np.flatnonzero(norms == 0)[0])}")
        stiffness = real_array(self.stiffness, (q,), "penalty_lines.stiffness", non_negative=True)
        _set(self, particles=particles, points=points, directions=directions / norms[:, None], stiffness=stiffness)

    @classmethod
    def create(cls, particles, points, directions, stiffness) -> "PenaltyLines":
        """The same as the constructor, by the name the builders have always called."""
        return cls(particles, points, directions, stiffness)


#: The spatial dimensions a scene may have.
DIMENSIONS = (2, 3)

#: How a port couples its particle to the outside (:class:`Port`).
FORCE, MOTION, PROBE = "force", "motion", "probe"
PORT_KINDS = (FORCE, MOTION, PROBE)
#: A port's name: it becomes the first part of FMI structured names (``top.fx``), so letters, digits and
#: ``_``, starting with a letter.
PORT_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
#: The longest port name (a variable's name is the port's, a dot and the quantity).
PORT_NAME_LIMIT = 64


@dataclass(frozen=True)
class Port:
    """A named point where a scene meets the outside; checked at construction (its particle by the scene).

    * ``force``: a force acts on the particle (an input, held over a communication step); its
      position and velocity are published. The handle of a scene without ports is one.
    * ``motion``: the particle follows a prescribed motion, a degree of freedom the solve does not
      have (like a pinned particle's, but moving), and the force the scene pulls it with is
      published. Its mass is the driver's: it takes no part in the scene's dynamics.
    * ``probe``: nothing acts; the particle's position and velocity are published.
    """

    name: str
    particle: int
    kind: str = FORCE

    def __post_init__(self):
        if not (isinstance(self.name, str) and len(self.name) <= PORT_NAME_LIMIT and PORT_NAME.fullmatch(self.name)):
            raise SceneError(f"`ports.name` must be a name of letters, digits and _ starting with a letter (at most "
                             f"{PORT_NAME_LIMIT} characters: it starts the FMU's variable names), got {self.name!r:.80}")
        if not _is_index(self.particle) or self.particle < 0:
            raise SceneError(f"`ports.particle` of port {self.name!r} must be a particle index, got {self.particle!r:.80}")
        if self.kind not in PORT_KINDS:
            raise SceneError(f"`ports.drive` of port {self.name!r} must be one of {', '.join(PORT_KINDS[:2])}, got "
                             f"{self.kind!r:.80}")
        _set(self, particle=int(self.particle))


@dataclass(frozen=True)
class Scene:
    """Immutable configuration of a mass-spring system; checked at construction.

    Attributes
    ----------
    mass : ndarray, shape (n,)
        Particle masses, kg (positive for free particles); one number stands for every particle.
    pinned : ndarray of bool, shape (n,)
        Pinned particles never move. Its length is the number of particles.
    dim : int
        Spatial dimension (2 or 3).
    springs : Springs or None
    penalty_lines : PenaltyLines or None
    gravity : ndarray, shape (dim,), or None
        m/s^2.
    linear_damping : float
        Damping of every particle's velocity, ``f = -c v``, N s/m.
    handle : int or None
        Particle the dragging force acts on (a free one). A scene with ports has none, or a force
        port's particle: the generic MassSpring FMU drags it.
    ports : tuple of Port
        Named force ports, motion ports and probes, each on its own free particle (see :class:`Port`);
        ``()``: the handle alone is the scene's force port.

    Derived: :attr:`prescribed`, the particles whose motion is not solved for (pinned or motion
    ports), and :attr:`loaded_particles`, those the force inputs act on.
    """

    mass: np.ndarray
    pinned: np.ndarray
    dim: int
    springs: Springs | None = None
    penalty_lines: PenaltyLines | None = None
    gravity: np.ndarray | None = None
    linear_damping: float = 0.0
    handle: int | None = None
    ports: tuple = ()

    def __post_init__(self):
        pinned = np.asarray(self.pinned)
        if pinned.dtype != bool or pinned.ndim != 1 or not pinned.size:
            raise SceneError(f"`pinned` must be a non-empty bool mask over the particles, got {self.pinned!r:.80}")
        n = pinned.shape[0]
        mass = real_array(self.mass, (n,), "particles.mass")
        ports = self._checked_ports(pinned)
        solved = ~pinned
        solved[[p.particle for p in ports if p.kind == MOTION]] = False  # (a motion port's mass is its driver's)
        free_mass = mass[solved]
        if np.any(free_mass <= 0):
            raise SceneError(f"`particles.mass` must be positive for free particles, got {float(free_mass.min())!r}")
        if not (_is_index(self.dim) and self.dim in DIMENSIONS):
            raise SceneError(f"`dim` must be one of {DIMENSIONS}, got {self.dim!r:.80}")
        for name, kind in (("springs", Springs), ("penalty_lines", PenaltyLines)):
            part = getattr(self, name)
            if part is not None and not isinstance(part, kind):
                raise SceneError(f"`{name}` must be a {kind.__name__} or None, got {type(part).__name__}")
        if self.springs is not None:
            index_array(self.springs.pairs, "springs.pairs", n=n, pairs=True)
        if self.penalty_lines is not None:
            index_array(self.penalty_lines.particles, "penalty_lines.particles", n=n)
            if self.penalty_lines.points.shape[1] != self.dim:
                raise SceneError(f"`penalty_lines.points` must be points in {self.dim}-D (the scene's `dim`), "
                                 f"got {self.penalty_lines.points.shape[1]}-D ones")
        gravity = None if self.gravity is None else real_array(self.gravity, (self.dim,), "gravity")
        linear_damping = float(real_array(self.linear_damping, (), "linear_damping", non_negative=True))
        handle = None if self.handle is None else particle_index(self.handle, n, "handle")
        if handle is not None and pinned[handle]:
            raise SceneError(f"`handle` = {handle} is pinned (in `particles.pinned`): the dragging force would move "
                             "nothing")
        if ports and handle is not None and handle not in [p.particle for p in ports if p.kind == FORCE]:
            raise SceneError(f"`handle` = {handle} is not a force port's particle; a scene with `ports` is driven "
                             "through them (leave `handle` out, or name a force port's particle)")
        _set(self, mass=mass, pinned=pinned.copy(), gravity=gravity, linear_damping=linear_damping, handle=handle,
             ports=ports)

    def _checked_ports(self, pinned: np.ndarray) -> tuple:
        if not isinstance(self.ports, (list, tuple)) or not all(isinstance(p, Port) for p in self.ports):
            raise SceneError(f"`ports` must be a list of ports, got {self.ports!r:.80}")
        names, particles = {}, {}
        for port in self.ports:
            particle_index(port.particle, pinned.shape[0], f"ports.particle` of port `{port.name}")
            if pinned[port.particle]:
                raise SceneError(f"`ports.particle` of port {port.name!r} is particle {port.particle}, which is pinned "
                                 "(in `particles.pinned`): a pinned particle neither moves with a force nor follows "
                                 "a motion")
            if port.name in names:
                raise SceneError(f"`ports.name` {port.name!r} is given twice")
            if port.particle in particles:
                raise SceneError(f"`ports.particle` {port.particle} has two ports, {particles[port.particle]!r} and "
                                 f"{port.name!r}; a particle has at most one")
            names[port.name], particles[port.particle] = port, port.name
        return tuple(self.ports)

    @property
    def prescribed(self) -> np.ndarray:
        """The particles whose motion is not solved for: the pinned ones and the motion ports' (a new array)."""
        prescribed = self.pinned.copy()
        prescribed[[p.particle for p in self.ports if p.kind == MOTION]] = True
        return prescribed

    @property
    def loaded_particles(self) -> np.ndarray:
        """The particles the force inputs act on, in the order of the inputs: the force ports', or the handle."""
        if self.ports:
            return np.array([p.particle for p in self.ports if p.kind == FORCE], dtype=np.int64)
        return np.array([] if self.handle is None else [self.handle], dtype=np.int64)

    def ports_of(self, kind: str) -> tuple:
        return tuple(port for port in self.ports if port.kind == kind)

    @property
    def n_particles(self) -> int:
        return self.mass.shape[0]

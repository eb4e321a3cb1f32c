"""Never silently wrong, compiled: the checks a step passes before its state is kept.

The compiled twin of :mod:`integrator.stepping.guard`, decision for decision: a step is not
physical when it created more than ``scene.guard.energy_gain`` of the energy it moved
(:meth:`integrator.model.system.MassSpringSystem.energy_balance`), or, for a step computed with the
Jacobian at its start, when a spring's tension left that linear model by more than
``scene.guard.linearization`` times the forces the step involves
(:meth:`~integrator.model.system.MassSpringSystem.linearization_error`).
"""

import math

#: The per-spring functions the large scenes' threaded sums share (:mod:`integrator.kernels.forces`), inlined into
#: each caller (see :mod:`integrator.compiled`).
INLINE = ("spring_energy", "spring_miss", "largest")


def energy_balance(y0, y1, drag, scene):
    """``(gain, scale)``: the energy a step from ``y0`` to ``y1`` (shape (2 ndof,)) created, and the energy it moved."""
    n = y0.shape[0] // 2
    dim, mass, gravity = scene.dim, scene.mass, scene.gravity
    kinetic0 = kinetic1 = 0.0
    for k in range(n):
        kinetic0 += mass[k] * y0[n + k] * y0[n + k]
        kinetic1 += mass[k] * y1[n + k] * y1[n + k]
    kinetic0, kinetic1 = 0.5 * kinetic0, 0.5 * kinetic1
    elastic0, elastic1 = elastic_energy(y0, scene), elastic_energy(y1, scene)
    work = moved = 0.0
    free_index = scene.free_index
    for p in range(n // dim):
        if free_index[p * dim] < 0:  # (a prescribed particle's weight is its driver's to carry)
            continue
        particle = 0.0
        for r in range(dim):
            particle += gravity[p * dim + r] * (y1[p * dim + r] - y0[p * dim + r])
        work += particle
        moved += abs(particle)
    dragged = load_work(y0, y1, drag, scene)
    driven = drive_work(y0, y1, scene)
    work += dragged + driven
    moved += abs(dragged) + abs(driven)
    gain = (kinetic1 - kinetic0) + (elastic1 - elastic0) - work
    return gain, kinetic0 + kinetic1 + elastic0 + elastic1 + moved


def load_work(y0, y1, drag, scene):
    """The work of the drag (held over the step) over the loaded particles' displacements."""
    loaded, dim = scene.loaded, scene.dim
    work = 0.0
    for j in range(loaded.shape[0]):
        for r in range(dim):
            work += drag[j * dim + r] * (y1[loaded[j] * dim + r] - y0[loaded[j] * dim + r])
    return work


def drive_work(y0, y1, scene):
    """The work the drivers of moving prescribed particles did over a step
    (:meth:`integrator.model.system.MassSpringSystem.drive_work`: minus the springs' force on the
    prescribed end, by the trapezoidal rule, times its displacement)."""
    n = y0.shape[0] // 2
    pairs, spring, dim, free_index = scene.pairs, scene.spring, scene.dim, scene.free_index
    work = 0.0
    for j in range(scene.drive_springs.shape[0]):
        s = scene.drive_springs[j]
        a, b = pairs[s, 0] * dim, pairs[s, 1] * dim
        moved_a = moved_b = 0.0  # the springs' mean force on each end, dotted with that end's displacement
        for y in (y0, y1):
            length2 = closing = 0.0
            for r in range(dim):
                d = y[b + r] - y[a + r]
                length2 += d * d
                closing += d * (y[n + b + r] - y[n + a + r])
            length = math.sqrt(length2)
            if length > 0.0:
                scale = spring[s, 0] * (1.0 - spring[s, 1] / length) + spring[s, 2] * closing / length2
            else:
                scale = spring[s, 0]
            for r in range(dim):
                on_a = 0.5 * scale * (y[b + r] - y[a + r])
                moved_a += on_a * (y1[a + r] - y0[a + r])
                moved_b -= on_a * (y1[b + r] - y0[b + r])
        if free_index[a] < 0:
            work -= moved_a
        if free_index[b] < 0:
            work -= moved_b
    return work


def elastic_energy(y, scene):
    """The springs' and penalty lines' energy at ``y``."""
    pairs, spring, dim = scene.pairs, scene.spring, scene.dim
    energy = 0.0
    for s in range(pairs.shape[0]):
        energy += spring_energy(y, pairs[s, 0] * dim, pairs[s, 1] * dim, dim, spring[s, 0], spring[s, 1])
    lines, line_data = scene.line_particles, scene.line_data
    for q in range(lines.shape[0]):
        p = lines[q] * dim
        along = 0.0
        for r in range(dim):
            along += (y[p + r] - line_data[q, r]) * line_data[q, dim + r]
        across = 0.0
        for r in range(dim):
            offset = y[p + r] - line_data[q, r] - along * line_data[q, dim + r]
            across += offset * offset
        energy += 0.5 * line_data[q, 2 * dim] * across
    return energy


def linearization_error(y0, y1, h, drag, scene):
    """``(error, scale)``: the largest tension a model linear in the step misses, and the step's forces, N."""
    n = y0.shape[0] // 2
    dim, mass, gravity = scene.dim, scene.mass, scene.gravity
    scale = 0.0
    for p in range(n // dim):
        change = weight = 0.0
        for r in range(dim):
            dv = y1[n + p * dim + r] - y0[n + p * dim + r]
            change += dv * dv
            weight += gravity[p * dim + r] * gravity[p * dim + r]
        scale += mass[p * dim] * math.sqrt(change) / h + math.sqrt(weight)
    loaded = scene.loaded
    for j in range(loaded.shape[0]):
        pull = 0.0
        for r in range(dim):
            pull += drag[j * dim + r] * drag[j * dim + r]
        scale += math.sqrt(pull)
    pairs, spring = scene.pairs, scene.spring
    error = tension = 0.0
    for s in range(pairs.shape[0]):
        missed, held = spring_miss(y0, y1, pairs[s, 0] * dim, pairs[s, 1] * dim, dim, spring[s, 0], spring[s, 1])
        error, tension = largest(error, missed), largest(tension, held)
    return error, scale + tension


def spring_energy(y, a, b, dim, stiffness, rest_length):
    """The elastic energy of the spring between the particles at ``y[a:a + dim]`` and ``y[b:b + dim]``."""
    length2 = 0.0
    for r in range(dim):
        d = y[a + r] - y[b + r]
        length2 += d * d
    stretch = math.sqrt(length2) - rest_length
    return 0.5 * stiffness * stretch * stretch


def spring_miss(y0, y1, a, b, dim, stiffness, rest_length):
    """``(k |l1 - (l0 + u0 . dd)|, k |l0 - rest|)`` of the spring between the particles at ``a`` and ``b`` (flat
    offsets) over a step from ``y0`` to ``y1``: the tension a model linear in the step misses, and the tension at
    ``y0``."""
    l0 = l1 = along = 0.0
    for r in range(dim):
        d0 = y0[a + r] - y0[b + r]
        d1 = y1[a + r] - y1[b + r]
        l0 += d0 * d0
        l1 += d1 * d1
        along += d0 * (d1 - d0)
    l0, l1 = math.sqrt(l0), math.sqrt(l1)
    along = along / l0 if l0 > 0.0 else 0.0
    return stiffness * abs(l1 - (l0 + along)), stiffness * abs(l0 - rest_length)


def largest(largest_yet, value):
    """The larger of the two, a NaN winning and staying (numpy's max): the guard refuses it."""
    return value if value > largest_yet or value != value else largest_yet


def physical(y0, y1, h, drag, scene, linearized):
    """Whether a step of ``h`` from ``y0`` to ``y1`` passes the guard (``linearized``: also the linearization's)."""
    return gains_no_energy(y0, y1, drag, scene) and (not linearized or holds_linearization(y0, y1, h, drag, scene))


def corrected_physical(y0, refused, y1, h, drag, scene):
    """Whether a step from ``y0`` refused in ``refused`` and corrected to ``y1`` passes the guard: the energy from
    ``y0``, the linearization from ``refused`` (where the correction was linearized); the numpy twin's
    ``checked_correction``."""
    return gains_no_energy(y0, y1, drag, scene) and holds_linearization(refused, y1, h, drag, scene)


def gains_no_energy(y0, y1, drag, scene):
    """The energy test: the step created at most ``scene.guard.energy_gain`` of the energy it moved."""
    gain, scale = energy_balance(y0, y1, drag, scene)
    return gain <= scene.guard.energy_gain * scale


def holds_linearization(y0, y1, h, drag, scene):
    """The linearization test: the springs at ``y1`` within ``scene.guard.linearization`` times the forces of the
    model linear at ``y0``."""
    error, forces = linearization_error(y0, y1, h, drag, scene)
    return error <= scene.guard.linearization * forces


def interval_growth(y0, y1, seconds, drag, scene):
    """``(gain, held)`` of an interval of ``seconds`` from ``y0`` to ``y1``
    (:meth:`integrator.model.system.MassSpringSystem.interval_growth`, decision for decision)."""
    gain, _ = energy_balance(y0, y1, drag, scene)
    n = y0.shape[0] // 2
    dim, mass, gravity = scene.dim, scene.mass, scene.gravity
    kinetic0 = 0.0
    for k in range(n):
        kinetic0 += mass[k] * y0[n + k] * y0[n + k]
    held = 0.5 * kinetic0 + elastic_energy(y0, scene)
    loads = 0.0  # (``gravity`` holds each dof's weight, m g)
    for p in range(n // dim):
        particle = weight = 0.0
        for r in range(dim):
            particle += gravity[p * dim + r] * (y1[p * dim + r] - y0[p * dim + r])
            weight += gravity[p * dim + r] * gravity[p * dim + r]
        held += abs(particle)
        if weight > 0.0:
            loads += weight / mass[p * dim]
    held += 0.5 * loads * seconds * seconds
    held += abs(load_work(y0, y1, drag, scene)) + abs(drive_work(y0, y1, scene))
    loaded = scene.loaded
    for j in range(loaded.shape[0]):
        pull = 0.0
        for r in range(dim):
            pull += drag[j * dim + r] * drag[j * dim + r]
        held += 0.5 * pull / mass[loaded[j] * dim] * seconds * seconds
    return gain, held


def observables(y, scene):
    """``(kinetic, potential, max_strain)`` at ``y`` (shape (2 ndof,)): what an FMU publishes after a step.

    :meth:`integrator.model.system.MassSpringSystem.energy` (kinetic; springs,
    penalty lines and gravity) and :func:`integrator.model.builders.max_strain`
    (over springs of positive rest length; infinite for a non-finite length)
    in one pass, for the few microseconds numpy's dozen calls cost many times.
    """
    n = y.shape[0] // 2
    dim, mass, gravity = scene.dim, scene.mass, scene.gravity
    kinetic = 0.0
    weight = 0.0  # the work of gravity from the origin, sum of m g . x
    for k in range(n):
        kinetic += mass[k] * y[n + k] * y[n + k]
        weight += gravity[k] * y[k]
    pairs, spring = scene.pairs, scene.spring
    strain = 0.0
    for s in range(pairs.shape[0]):
        rest = spring[s, 1]
        if rest > 0.0:
            a, b = pairs[s, 0] * dim, pairs[s, 1] * dim
            length2 = 0.0
            for r in range(dim):
                d = y[a + r] - y[b + r]
                length2 += d * d
            length = math.sqrt(length2)
            strain = max(strain, abs(length - rest) / rest) if math.isfinite(length) else math.inf
    return 0.5 * kinetic, elastic_energy(y, scene) - weight, strain

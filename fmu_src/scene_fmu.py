"""One FMU per scene: a scene file with named ports, exported with its own variables (``stiffspring build --scene``).

FMI plumbing only. :func:`scene_slave` makes the slave class of one scene: :class:`MassSpring`
with the scene embedded (no `scene` parameter: the file is in the FMU's resources) and, in place
of the handle's fx .. vz, variables named per port with FMI 2's structured names:

* a force port ``P``: inputs ``P.fx, P.fy, P.fz`` (N); outputs ``P.x .. P.vz``;
* a motion port ``P``: inputs ``P.x, P.y, P.z`` (m) and ``P.vx, P.vy, P.vz`` (m/s), the driver's
  position and velocity at the start of each communication step (the particle then moves as
  ``x_in + v_in (t - t_n)``, :mod:`integrator.model.ports`); outputs ``P.fx, P.fy, P.fz``, the
  mean force the scene pulled the driver with over the step (impulse / H, which conserves
  momentum across the coupling), and ``P.fx_end .. P.fz_end``, the force at the step's end;
* a probe ``P``: outputs ``P.x .. P.vz``.

Its ``OSP_PORTS`` are what :func:`fmu_src.osp.osp_model_description` writes as OSP-IS variable
groups, which libcosim reads from ``<Model>_OspModelDescription.xml`` beside the FMU.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from integrator.model.builders import load_scene
from integrator.model.ports import PortLedger, driven
from integrator.model.scene import FORCE, MOTION, PROBE

from .declarations import CONTINUOUS, Input, Output
from .mass_spring import HANDLE_OUTPUTS, MassSpring
from .osp import MECHANICAL, OBSERVED

AXES = ("x", "y", "z")
#: A port's position and velocity variables, then its force's, by the axes.
POSITION, VELOCITY = AXES, tuple(f"v{axis}" for axis in AXES)
FORCE_NAMES = tuple(f"f{axis}" for axis in AXES)
END_FORCE_NAMES = tuple(f"f{axis}_end" for axis in AXES)
#: The resource an exported FMU's scene is kept in.
SCENE_RESOURCE = "scene.json"


def _port_variables(port, position: np.ndarray, velocity: np.ndarray) -> dict:
    """The variables of one port, by their structured names (a motion port's inputs start at the
    particle's initial position and velocity)."""
    name, variables = port.name, {}
    if port.kind == MOTION:
        for axis, value in zip(POSITION, position):
            variables[f"{name}.{axis}"] = Input("Real", float(value), f"position of port {name}'s driver at the start "
                                                f"of each communication step, {axis}", unit="m")
        for axis, value in zip(VELOCITY, velocity):
            variables[f"{name}.{axis}"] = Input("Real", float(value), f"velocity of port {name}'s driver over each "
                                                f"communication step, {axis[1]}", unit="m/s")
        for axis, force in zip(AXES, FORCE_NAMES):
            variables[f"{name}.{force}"] = Output("Real", CONTINUOUS, f"mean force the scene pulls port {name}'s "
                                                  f"driver with over the last communication step (impulse / step), "
                                                  f"{axis}", unit="N")
        for axis, force in zip(AXES, END_FORCE_NAMES):
            variables[f"{name}.{force}"] = Output("Real", CONTINUOUS, f"force the scene pulls port {name}'s driver "
                                                  f"with at the end of the last communication step, {axis}", unit="N")
        return variables
    if port.kind == FORCE:
        for axis, force in zip(AXES, FORCE_NAMES):
            variables[f"{name}.{force}"] = Input("Real", 0.0, f"force on port {name}, {axis}", unit="N")
    what = "probe" if port.kind == PROBE else "port"
    for axis in POSITION:
        variables[f"{name}.{axis}"] = Output("Real", CONTINUOUS, f"position of {what} {name}, {axis}", unit="m")
    for axis in VELOCITY:
        variables[f"{name}.{axis}"] = Output("Real", CONTINUOUS, f"velocity of {what} {name}, {axis[1]}", unit="m/s")
    return variables


class PortedScene(MassSpring):
    """The base of an exported scene's slave class (:func:`scene_slave` sets its scene and variables)."""

    description = "Mass-spring scene with coupling ports"
    #: The scene file, beside the slave module (in the FMU's resources); set per class.
    SCENE_FILE: Path
    #: The scene's ports, in declaration order; set per class.
    PORTS: tuple = ()

    # the scene is the class's own, not a parameter; the ports' variables replace the handle's
    @property
    def scene(self) -> str:
        """The scene file in this instance's resources (the class, imported once per process, may have
        been made from another copy of the FMU, which a host such as fmpy deletes after its run)."""
        if self.resources:
            return str(Path(self.resources) / self.SCENE_FILE.name)
        return str(self.SCENE_FILE)

    fx = fy = fz = None
    x = y = z = vx = vy = vz = None

    def _handle_of(self, scene) -> int:
        return -1  # (no handle: every force input is a port's)

    def _inputs(self, names) -> np.ndarray:
        """The named inputs' values, checked: finite floats tested inline (every step's path), anything else
        by the checker (which refuses naming the first bad one)."""
        values = [self.__dict__[name] for name in names]
        if not all(type(value) is float for value in values) or not np.isfinite(sum(values)):
            values = self.checked(*names)
        return np.array(values, dtype=float)

    def loads(self, system):
        """The force on each force port's particle, from its inputs."""
        return self._inputs(self._force_inputs)

    def start_state(self, system, state):
        """``state`` with each motion port's particle at its driver's position and velocity (the inputs)."""
        if not self._motion_inputs:
            return state
        values = self._inputs(self._motion_inputs).reshape(-1, 2, 3)
        return driven(system, state, values[:, 0], values[:, 1])

    def _publish(self, system, state, plan=None, step=None):
        values = self.__dict__
        for names, particle in self._observed:
            values.update(zip(names, state.x[3 * particle:3 * particle + 3].tolist()
                              + state.v[3 * particle:3 * particle + 3].tolist()))
        if self._reaction_outputs:
            ledger = system.derived(PortLedger)
            if step is None:
                mean = end = ledger.port_forces(state)
            else:
                start, H, drag = step
                mean, end = ledger.reactions(start, state, H, drag)
            for (mean_names, end_names), mean_force, end_force in zip(self._reaction_outputs, mean, end):
                values.update(zip(mean_names, mean_force.tolist()))
                values.update(zip(end_names, end_force.tolist()))
        super()._publish_scene(system, state, plan)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        ports = self.PORTS
        self._force_inputs = [f"{p.name}.{force}" for p in ports if p.kind == FORCE for force in FORCE_NAMES]
        self._motion_inputs = [f"{p.name}.{axis}" for p in ports if p.kind == MOTION for axis in POSITION + VELOCITY]
        self._observed = [([f"{p.name}.{axis}" for axis in POSITION + VELOCITY], p.particle)
                          for p in ports if p.kind != MOTION]
        self._reaction_outputs = [([f"{p.name}.{force}" for force in FORCE_NAMES],
                                   [f"{p.name}.{force}" for force in END_FORCE_NAMES])
                                  for p in ports if p.kind == MOTION]

    def to_xml(self, model_options=None):
        root = super().to_xml(model_options)
        root.set("variableNamingConvention", "structured")  # (top.fx: the port `top`'s fx)
        return root


def _initial_dependencies(ports) -> dict:
    """What each output's initial value depends on: a port's position and velocity on nothing set
    (the scene's) or, for a motion port's force, its own inputs and the springs' stiffness and damping."""
    dependencies = {name: deps for name, deps in MassSpring.INITIAL_DEPENDENCIES.items()
                    if name not in HANDLE_OUTPUTS}
    motion_inputs = [f"{p.name}.{axis}" for p in ports if p.kind == MOTION for axis in POSITION + VELOCITY]
    motion_positions = [f"{p.name}.{axis}" for p in ports if p.kind == MOTION for axis in POSITION]
    for name in ("kinetic_energy", "potential_energy", "max_strain"):
        dependencies[name] = tuple(dep for dep in dependencies[name] if dep != "scene") + tuple(
            motion_inputs if name == "kinetic_energy" else motion_positions)
    for port in ports:
        if port.kind == MOTION:
            own = tuple(f"{port.name}.{axis}" for axis in POSITION + VELOCITY)
            for force in FORCE_NAMES + END_FORCE_NAMES:
                dependencies[f"{port.name}.{force}"] = own + ("k", "c")
        else:
            for axis in POSITION + VELOCITY:
                dependencies[f"{port.name}.{axis}"] = ()
    return dependencies


#: The classes made so far, by name and scene file: pythonfmu's loader runs the slave module's code again
#: at every instantiation, where its ``__file__`` may name a copy of the FMU a host has deleted since.
_MADE: dict[tuple[str, str], type] = {}


def scene_slave(name: str, scene_file: Path) -> type:
    """The slave class ``name`` of the scene in ``scene_file`` (a scene file with ports): its variables
    are MassSpring's but `scene` and the handle's, then each port's, in the scene's order. Made once
    per process (see :data:`_MADE`); an instance reads the scene from its own resources."""
    key = (name, str(scene_file))
    if key not in _MADE:
        _MADE[key] = _made(name, Path(scene_file))
    return _MADE[key]


def _made(name: str, scene_file: Path) -> type:
    setup = load_scene(str(scene_file))
    ports = setup.scene.ports
    namespace = {"SCENE_FILE": Path(scene_file), "PORTS": ports,
                 "OSP_PORTS": tuple((p.name, OBSERVED if p.kind == PROBE else MECHANICAL) for p in ports),
                 "description": f"Mass-spring scene {name} ({len(ports)} port(s): "
                                f"{', '.join(f'{p.name} by {p.kind}' for p in ports)}), integrated by the method "
                                "the `method` parameter chooses",
                 "INITIAL_DEPENDENCIES": _initial_dependencies(ports), "__module__": __name__}
    for port in ports:
        namespace.update(_port_variables(port, setup.positions[port.particle], setup.velocities[port.particle]))
    return type(name, (PortedScene,), namespace)

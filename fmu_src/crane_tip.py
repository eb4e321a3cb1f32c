"""The CraneTip FMU: a crane's tip moving on a prescribed path, reading back the force a tether pulls it with.

The kinematic source of the tether pipeline (docs/ports.md): connected to an exported scene's
motion port (this FMU's ``tip.x .. tip.vz`` to the port's inputs, the port's mean force to
``tip.fx .. tip.fz``), it moves the top of the tether as a slewing, heaving crane would.

The tip starts at ``(x0, y0, z0)`` at rest. It slews by ``slew_angle`` about a vertical axis
``radius`` away (the axis at ``x0 - radius``), along ``slew_angle (1 - cos(pi t / slew_time)) / 2``
(smooth: at rest at both ends), and heaves by ``heave (1 - cos(2 pi t / heave_period)) / 2``.
Its outputs are the path's exact position and velocity at each communication point. The forces
read back are held over the step they were read for; the FMU adds up their impulse (the momentum
it received: with the tether's mean force, what the tether lost) and publishes the last one's
magnitude as the hook load. Outputs depend on no input within a step (sampled, as DragController).
"""

from __future__ import annotations

import math

from .declarations import CONTINUOUS, TIME_FIELD, TUNABLE, Input, Output, Parameter, StateField, real
from .osp import MECHANICAL
from .slave_support import ParameterError, SafeSlave

AXES = ("x", "y", "z")


def tip_motion(t: float, *, x0, y0, z0, radius, slew_angle, slew_time, heave, heave_period):
    """``(position, velocity)`` of the tip ``t`` seconds after the start (see the module docstring)."""
    if t < slew_time:
        phase = math.pi * t / slew_time
        angle = 0.5 * slew_angle * (1.0 - math.cos(phase))
        rate = 0.5 * slew_angle * math.pi / slew_time * math.sin(phase)
    else:
        angle, rate = slew_angle, 0.0
    omega = 2.0 * math.pi / heave_period
    position = (x0 - radius + radius * math.cos(angle), y0 + radius * math.sin(angle),
                z0 + 0.5 * heave * (1.0 - math.cos(omega * t)))
    velocity = (-radius * math.sin(angle) * rate, radius * math.cos(angle) * rate, 0.5 * heave * omega * math.sin(omega * t))
    return position, velocity


class CraneTip(SafeSlave):
    """A crane tip on a prescribed slewing and heaving path, with the tether's pull as its input."""

    author = "stiffspring"
    description = ("A crane tip moving on a prescribed path (slew and heave), the kinematic source of the tether "
                   "pipeline: its position and velocity out, the force a tether pulls it with in.")

    OSP_PORTS = (("tip", MECHANICAL),)
    PATH = ("x0", "y0", "z0", "radius", "slew_angle", "slew_time", "heave", "heave_period")
    INITIAL_DEPENDENCIES = {
        **{f"tip.{axis}": ("x0", "y0", "z0") for axis in AXES},
        **{f"tip.v{axis}": () for axis in AXES},  # (at rest at the start)
        **{f"impulse_{axis}": () for axis in AXES},
        "hook_load": (),
    }

    x0 = Parameter("Real", TUNABLE, 0.0, "start of the tip, x", unit="m")
    y0 = Parameter("Real", TUNABLE, 0.0, "start of the tip, y", unit="m")
    z0 = Parameter("Real", TUNABLE, 0.0, "start of the tip, z", unit="m")
    radius = Parameter("Real", TUNABLE, 10.0, "distance of the tip from the slewing axis", unit="m",
                       check=real(minimum=0.0))
    slew_angle = Parameter("Real", TUNABLE, 0.5, "angle the crane slews by", unit="rad")
    slew_time = Parameter("Real", TUNABLE, 4.0, "time the slew takes", unit="s", check=real(minimum=0.0, strict=True))
    heave = Parameter("Real", TUNABLE, 0.5, "height of the heave, crest to trough", unit="m")
    heave_period = Parameter("Real", TUNABLE, 6.0, "period of the heave", unit="s", check=real(minimum=0.0, strict=True))
    # (structured names are no Python identifiers: declared into the class namespace by name)
    locals().update({f"tip.f{axis}": Input("Real", 0.0, f"force the tether pulls the tip with, {axis}", unit="N")
                     for axis in AXES})
    locals().update({f"tip.{axis}": Output("Real", CONTINUOUS, f"position of the tip, {axis}", unit="m")
                     for axis in AXES})
    locals().update({f"tip.v{axis}": Output("Real", CONTINUOUS, f"velocity of the tip, {axis}", unit="m/s")
                     for axis in AXES})
    locals().update({f"impulse_{axis}": Output("Real", CONTINUOUS, f"impulse the tip received from the start, {axis}",
                                               unit="N.s") for axis in AXES})
    hook_load = Output("Real", CONTINUOUS, "magnitude of the last force read", unit="N")

    INTERNAL_STATE = (StateField("start_time", "_start_time", TIME_FIELD),)

    def make_plan(self) -> dict:
        return dict(zip(self.PATH, self.checked(*self.PATH)))

    def _move_to(self, t: float) -> None:
        position, velocity = tip_motion(t - self._start_time, **self.plan())
        if not all(map(math.isfinite, position + velocity)):
            raise ParameterError(f"the tip's path at t = {t!r} s is not finite ({', '.join(self.PATH)} = "
                                 f"{', '.join(repr(value) for value in self.plan().values())}).")
        values = self.__dict__
        values.update(zip([f"tip.{axis}" for axis in AXES], position))
        values.update(zip([f"tip.v{axis}" for axis in AXES], velocity))

    def initialize(self):
        self.checked(*(f"tip.f{axis}" for axis in AXES))
        self.__dict__.update({f"impulse_{axis}": 0.0 for axis in AXES})
        self.hook_load = 0.0
        self._move_to(self._start_time)

    def advance(self, current_time, step_size):
        forces = self.checked(*(f"tip.f{axis}" for axis in AXES))
        impulses = [self.__dict__[f"impulse_{axis}"] + force * step_size for axis, force in zip(AXES, forces)]
        self._move_to(current_time + step_size)  # (checked first: nothing changes when it refuses)
        self.__dict__.update(zip([f"impulse_{axis}" for axis in AXES], impulses))
        self.hook_load = math.sqrt(sum(force * force for force in forces))

    def to_xml(self, model_options=None):
        root = super().to_xml(model_options)
        root.set("variableNamingConvention", "structured")
        return root

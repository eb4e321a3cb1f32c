"""The DragController FMU: a cursor dragging the particle through a spring-damper.

Closes the loop of the slides' interactive dragging: connected to
ParticleOnLine (its ``x, y, vx, vy`` outputs to this FMU's inputs, this FMU's
``fx, fy`` to the particle's inputs), it pulls the particle towards a cursor
that holds still or moves along a line or a circle.

Outputs are sampled, not direct feedthrough: at the end of each communication
step ``[t, t + H]`` the force ``kc (cursor(t + H) - p) - cc v`` is computed
from the cursor at ``t + H`` and the particle state ``p, v`` last set on the
inputs. Every co-simulation master (libcosim reads outputs only after a step)
then sees the same numbers.
"""

from __future__ import annotations

import math

from pythonfmu import Fmi2Causality, Fmi2Variability, Real, String

from .fmu_state import InvalidState, check_value
from .slave_support import ParameterError, SafeSlave, require_real

P, I, O = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output
TUNABLE, CONTINUOUS = Fmi2Variability.tunable, Fmi2Variability.continuous

PATHS = ("point", "line", "circle")


def cursor_position(path: str, t: float, *, target_x, target_y, direction, speed, radius) -> tuple[float, float]:
    """Where the cursor is ``t`` seconds after the start.

    ``point``: at ``(target_x, target_y)``; ``line``: leaves it at ``speed``
    along the angle ``direction``; ``circle``: goes round it at radius
    ``radius`` with tangential speed ``speed``, starting at angle 0.
    """
    if path == "point":
        return target_x, target_y
    if path == "line":
        return target_x + speed * t * math.cos(direction), target_y + speed * t * math.sin(direction)
    angle = speed * t / radius
    return target_x + radius * math.cos(angle), target_y + radius * math.sin(angle)


class DragController(SafeSlave):
    """Spring-damper drag ``f = kc (cursor - p) - cc v_p`` from a scripted cursor."""

    # At the start the cursor is at the target (the circle: radius further along x).
    INITIAL_DEPENDENCIES = {
        "fx": ("kc", "cc", "path", "target_x", "radius", "x", "vx"),
        "fy": ("kc", "cc", "path", "target_y", "y", "vy"),
        "cursor_x": ("path", "target_x", "radius"),
        "cursor_y": ("path", "target_y"),
    }

    author = "stiffspring"
    description = (
        "A cursor dragging a particle through a spring-damper (the interactive dragging of Baraff's "
        "implicit-methods example); connect it to ParticleOnLine."
    )

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.kc = 50.0
        self.cc = 5.0
        self.path = "point"
        self.target_x = 1.0
        self.target_y = 0.5
        self.direction = 0.0
        self.speed = 0.5
        self.radius = 0.5
        self.x = self.y = self.vx = self.vy = 0.0
        self.fx = self.fy = 0.0
        self.cursor_x = self.cursor_y = 0.0

        add = self.add_variable
        add(Real("kc", causality=P, variability=TUNABLE, description="cursor spring stiffness"), unit="N/m")
        add(Real("cc", causality=P, variability=TUNABLE, description="damping on the particle velocity"), unit="N.s/m")
        add(String("path", causality=P, variability=TUNABLE,
                   description="cursor path: point (fixed), line (from the target at speed along direction), "
                               "circle (round the target at radius, tangential speed)"))
        add(Real("target_x", causality=P, variability=TUNABLE,
                 description="cursor point, start of the line, or centre of the circle: x"), unit="m")
        add(Real("target_y", causality=P, variability=TUNABLE,
                 description="cursor point, start of the line, or centre of the circle: y"), unit="m")
        add(Real("direction", causality=P, variability=TUNABLE, description="direction of the line path"), unit="rad")
        add(Real("speed", causality=P, variability=TUNABLE, description="cursor speed on the line or circle"), unit="m/s")
        add(Real("radius", causality=P, variability=TUNABLE, description="radius of the circle path"), unit="m")
        add(Real("x", causality=I, variability=CONTINUOUS, description="particle x position"), unit="m")
        add(Real("y", causality=I, variability=CONTINUOUS, description="particle y position"), unit="m")
        add(Real("vx", causality=I, variability=CONTINUOUS, description="particle x velocity"), unit="m/s")
        add(Real("vy", causality=I, variability=CONTINUOUS, description="particle y velocity"), unit="m/s")
        add(Real("fx", causality=O, variability=CONTINUOUS, description="dragging force on the particle, x"), unit="N")
        add(Real("fy", causality=O, variability=CONTINUOUS, description="dragging force on the particle, y"), unit="N")
        add(Real("cursor_x", causality=O, variability=CONTINUOUS, description="cursor position, x"), unit="m")
        add(Real("cursor_y", causality=O, variability=CONTINUOUS, description="cursor position, y"), unit="m")


    def _parameters(self) -> dict:
        kc = require_real("kc", self.kc, minimum=0.0, what=" (cursor spring stiffness, N/m)")
        cc = require_real("cc", self.cc, minimum=0.0, what=" (damping, N s/m)")
        if not isinstance(self.path, str) or self.path not in PATHS:
            raise ParameterError(f"`path` = {self.path!r} is not a known cursor path; valid paths: {', '.join(PATHS)}.")
        geometry = dict(
            target_x=require_real("target_x", self.target_x, what=" (m)"),
            target_y=require_real("target_y", self.target_y, what=" (m)"),
            direction=require_real("direction", self.direction, what=" (rad)"),
            speed=require_real("speed", self.speed, what=" (m/s)"),
            radius=require_real("radius", self.radius, minimum=0.0, strict=self.path == "circle", what=" (m)"),
        )
        return dict(kc=kc, cc=cc, geometry=geometry)

    def _update_outputs(self, t: float) -> None:
        parameters = self._parameters()
        particle = [require_real(name, getattr(self, name), what=" (particle state input)")
                    for name in ("x", "y", "vx", "vy")]
        cx, cy = cursor_position(self.path, t - self._start_time, **parameters["geometry"])
        kc, cc = parameters["kc"], parameters["cc"]
        # Outputs change only once everything is checked.
        self.cursor_x, self.cursor_y = cx, cy
        self.fx = kc * (cx - particle[0]) - cc * particle[2]
        self.fy = kc * (cy - particle[1]) - cc * particle[3]

    def initialize(self):
        self._update_outputs(self._start_time)

    def advance(self, current_time, step_size):
        self._update_outputs(current_time + step_size)

    def internal_state(self) -> dict:
        return {"start_time": self._start_time}

    def check_internal_state(self, internal: dict):
        if set(internal) != {"start_time"}:
            raise InvalidState(f"DragController internal state fields must be start_time; got {sorted(internal)}")
        start_time = check_value("start_time", internal["start_time"], "Real")

        def apply():
            self._start_time = start_time

        return apply

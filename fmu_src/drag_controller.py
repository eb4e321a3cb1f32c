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

from .declarations import CONTINUOUS, TIME_FIELD, TUNABLE, Input, Output, Parameter, StateField, one_of, real
from .slave_support import ParameterError, SafeSlave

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
    if not math.isfinite(angle):
        raise ParameterError(f"the circle's angle `speed` * t / `radius` = {speed!r} * {t!r} / {radius!r} is not finite; "
                             "raise `radius` or lower `speed`.")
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

    kc = Parameter("Real", TUNABLE, 50.0, "cursor spring stiffness", unit="N/m", check=real(minimum=0.0))
    cc = Parameter("Real", TUNABLE, 5.0, "damping on the particle velocity", unit="N.s/m", check=real(minimum=0.0))
    path = Parameter("String", TUNABLE, "point",
                     "cursor path: point (fixed), line (from the target at speed along direction), "
                     "circle (round the target at radius, tangential speed)", check=one_of(PATHS, what="cursor path"))
    target_x = Parameter("Real", TUNABLE, 1.0, "cursor point, start of the line, or centre of the circle: x", unit="m")
    target_y = Parameter("Real", TUNABLE, 0.5, "cursor point, start of the line, or centre of the circle: y", unit="m")
    direction = Parameter("Real", TUNABLE, 0.0, "direction of the line path", unit="rad")
    speed = Parameter("Real", TUNABLE, 0.5, "cursor speed on the line or circle", unit="m/s")
    radius = Parameter("Real", TUNABLE, 0.5, "radius of the circle path", unit="m", check=real(minimum=0.0))
    x = Input("Real", 0.0, "particle x position", unit="m")
    y = Input("Real", 0.0, "particle y position", unit="m")
    vx = Input("Real", 0.0, "particle x velocity", unit="m/s")
    vy = Input("Real", 0.0, "particle y velocity", unit="m/s")
    fx = Output("Real", CONTINUOUS, "dragging force on the particle, x", unit="N")
    fy = Output("Real", CONTINUOUS, "dragging force on the particle, y", unit="N")
    cursor_x = Output("Real", CONTINUOUS, "cursor position, x", unit="m")
    cursor_y = Output("Real", CONTINUOUS, "cursor position, y", unit="m")

    INTERNAL_STATE = (StateField("start_time", "_start_time", TIME_FIELD),)

    def make_plan(self) -> dict:
        kc, cc, path, target_x, target_y, direction, speed, radius = self.checked(
            "kc", "cc", "path", "target_x", "target_y", "direction", "speed", "radius")
        if path == "circle" and radius == 0:
            raise ParameterError(f"`radius` must be > 0 for `path` = 'circle', got {radius!r} (radius of the circle path, m).")
        geometry = dict(target_x=target_x, target_y=target_y, direction=direction, speed=speed, radius=radius)
        return dict(kc=kc, cc=cc, path=path, geometry=geometry)

    def _update_outputs(self, t: float) -> None:
        parameters = self.plan()
        particle = self.checked("x", "y", "vx", "vy")
        cx, cy = cursor_position(parameters["path"], t - self._start_time, **parameters["geometry"])
        kc, cc = parameters["kc"], parameters["cc"]
        fx = kc * (cx - particle[0]) - cc * particle[2]
        fy = kc * (cy - particle[1]) - cc * particle[3]
        if not all(map(math.isfinite, (cx, cy, fx, fy))):
            raise ParameterError(f"the cursor ({cx!r}, {cy!r}) or the force ({fx!r}, {fy!r}) at t = {t!r} s is not finite "
                                 f"(`path` = {parameters['path']!r}, `speed` = {parameters['geometry']['speed']!r}, "
                                 f"`kc` = {kc!r}, `cc` = {cc!r}).")
        # Outputs change only once everything is checked.
        self.cursor_x, self.cursor_y = cx, cy
        self.fx, self.fy = fx, fy

    def initialize(self):
        self._update_outputs(self._start_time)

    def advance(self, current_time, step_size):
        self._update_outputs(current_time + step_size)

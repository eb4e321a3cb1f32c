"""The ParticleOnLine FMU: the slides' particle dragged off a penalty line.

FMI plumbing only: the physics is :mod:`integrator.model.particle` (order 1, the
slides' ``X' = [fx, fy - k y]``; order 2, ``m x'' = [fx, fy] + [0, -k y] - c v``),
its stability diagnostics :mod:`integrator.methods.stability`.

Each ``do_step`` runs the step plan the parameters decided (made once per
parameter change, :meth:`ParticleOnLine.make_plan`): with a method that has
a linear one-step map and fixed steps, the closed form prepared for the
communication step size (:func:`integrator.stepping.particle.particle_interval`);
otherwise :func:`integrator.advance` on the particle's dynamics.
"""

from __future__ import annotations

from math import isfinite

import numpy as np

from integrator import SecondOrderState, StepFailure, StepProposal, advance, make_method, substep_count
from integrator.methods.stability import particle_stability_note
from integrator.model.first_order import ParticleOnLineFirstOrder
from integrator.model.particle import ParticleOnLineSecondOrder, particle_dynamics, particle_velocity
from integrator.stepping.closed_form import check_growth
from integrator.stepping.particle import particle_interval
from integrator.stepping.plan import takes_closed_form

from .declarations import (CONTINUOUS, DISCRETE, FIXED, PROPOSAL_FIELD, TUNABLE, FieldType, Input, Output, Parameter,
                           StateField, count_output, integer_field, nullable, one_of, real, tuple_field)
from .fmu_state import InvalidState, float_list
from .slave_support import (ParameterError, SafeSlave, max_work_parameter, method_parameter, require_adaptive,
                            step_parameter, tolerance_parameter)


def _write_particle_state(state: list) -> dict:
    if len(state) == 2:
        return {"X": list(state)}
    return {"x": list(state[:2]), "v": list(state[2:])}


def _read_particle_state(name, value, fields, instance):
    """Order 1: ``{"X": [x, y]}``; order 2: ``{"x": [x, y], "v": [vx, vy]}`` (the documented format)."""
    keys = {"X"} if fields["order"] == 1 else {"x", "v"}
    if not isinstance(value, dict) or set(value) != keys:
        raise InvalidState(f"FMU state field {name!r} of order {fields['order']} must be an object with "
                           f"{', '.join(sorted(keys))}, got {value!r:.80}")
    if fields["order"] == 1:
        return float_list("X", value["X"], 2)
    return float_list("x", value["x"], 2) + float_list("v", value["v"], 2)


PARTICLE_STATE = FieldType(_write_particle_state, _read_particle_state)


class ParticlePlan:
    """What the parameters decide, checked once: the method and, on the closed form, the prepared intervals.

    ``prepared`` maps a communication step size to its closed form (see
    :func:`integrator.model.particle.particle_interval`) and substep count. Hosts'
    step sizes differ in their last bits from step to step (fmpy's are
    differences of grid times: half of its 1 ms steps differ from the other
    half), so a few of them are kept, not only the last.
    """

    __slots__ = ("order", "k", "h", "m", "c", "scheme", "tolerance", "max_work", "closed_form", "explicit",
                 "prepared")

    #: Step sizes whose closed form is kept; more (a host varying its step) start the collection again.
    MAX_PREPARED = 64

    def __init__(self, order, k, h, m, c, scheme, tolerance, max_work, closed_form):
        self.order, self.k, self.h, self.m, self.c = order, k, h, m, c
        self.scheme, self.tolerance, self.max_work, self.closed_form = scheme, tolerance, max_work, closed_form
        self.explicit = scheme.explicit
        self.prepared: dict[float, tuple] = {}

    def prepare(self, step_size: float) -> tuple:
        """``(interval, substeps)`` for ``step_size``, made and kept; StepFailure when the interval is not
        physical (it grows the particle's decaying motion: a method past its stability bound)."""
        if len(self.prepared) >= self.MAX_PREPARED:
            self.prepared.clear()
        n = substep_count(step_size, self.h)
        interval = particle_interval(self.order, self.scheme, step_size / n, n, self.k, self.m, self.c)
        try:
            check_growth(interval, self.scheme, step_size / n, n)
        except StepFailure as failure:
            raise StepFailure(f"{failure}{self.stability_note(step_size / n)}") from None
        found = self.prepared[step_size] = (interval, n)
        return found

    def substep(self, step_size: float) -> float:
        return step_size / substep_count(step_size, self.h)

    def stability_note(self, substep: float) -> str:
        return particle_stability_note(self.scheme, self.order, self.k, self.m, self.c, substep)


class ParticleOnLine(SafeSlave):
    """A particle in the plane, a penalty force ``[0, -k y]`` and a dragging force ``[fx, fy]``."""

    author = "stiffspring"
    description = (
        "Particle on a penalty line (Baraff's implicit-methods example), integrated with "
        "linearized implicit Euler or, for comparison, explicit or symplectic Euler."
    )

    k = Parameter("Real", TUNABLE, 1000.0, "penalty stiffness pulling the particle onto y = 0", unit="N/m",
                  check=real(minimum=0.0))
    h = step_parameter()
    method = method_parameter("; symplectic_euler needs order 2")
    tolerance = tolerance_parameter()
    order = Parameter("Integer", FIXED, 1, "1: first-order form X' = f (the slides'); 2: Newtonian m x'' = f - c v",
                      check=one_of((1, 2), what="order"), label="order of the equations")
    m = Parameter("Real", TUNABLE, 1.0, "particle mass (order 2)", unit="kg", check=real(minimum=0.0))
    c = Parameter("Real", TUNABLE, 0.0, "linear damping coefficient (order 2)", unit="N.s/m", check=real(minimum=0.0))
    x0 = Parameter("Real", FIXED, 0.0, "initial x position", unit="m")
    y0 = Parameter("Real", FIXED, 0.0, "initial y position", unit="m")
    vx0 = Parameter("Real", FIXED, 0.0, "initial x velocity (order 2)", unit="m/s")
    vy0 = Parameter("Real", FIXED, 0.0, "initial y velocity (order 2)", unit="m/s")
    fx = Input("Real", 0.0, "dragging force, x component", unit="N")
    fy = Input("Real", 0.0, "dragging force, y component", unit="N")
    x = Output("Real", CONTINUOUS, "particle x position", unit="m")
    y = Output("Real", CONTINUOUS, "particle y position", unit="m")
    vx = Output("Real", CONTINUOUS, "particle x velocity (order 1: the rate f(X))", unit="m/s")
    vy = Output("Real", CONTINUOUS, "particle y velocity (order 1: the rate f(X))", unit="m/s")
    constraint_error = Output("Real", CONTINUOUS, "distance |y| from the line y = 0", unit="m")
    substeps = Output("Integer", DISCRETE, "internal steps taken in the last communication step")
    max_work = max_work_parameter()

    # order 1 publishes the rate f(X) = [fx, fy - k y] as the velocity, order 2 the initial velocity
    INITIAL_DEPENDENCIES = {
        "x": ("x0",),
        "y": ("y0",),
        "vx": ("order", "vx0", "fx"),
        "vy": ("order", "vy0", "fy", "k", "y0"),
        "constraint_error": ("y0",),
        "substeps": (),
    }

    INTERNAL_STATE = (
        StateField("order", "_order", integer_field(1, 2)),
        StateField("state", "_state", nullable(PARTICLE_STATE)),
        StateField("proposal", "_proposal", PROPOSAL_FIELD),
        StateField("warned_unstable", "_warned_unstable", nullable(tuple_field(5))),
    )

    STATE_FIELD = "state"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._order = 1
        self._state = None  # the flat state, a list of floats: [x, y], order 2 [x, y, vx, vy]
        self._warned_unstable = None  # the parameters last warned about (a method past its stability bound)
        self._proposal = StepProposal()  # adaptive stepping: where the controller left off

    # -- the plan: parameters checked once per change --------------------
    def make_plan(self) -> ParticlePlan:
        k, h, method, m, c, tolerance, max_work = self.checked("k", "h", "method", "m", "c", "tolerance", "max_work")
        require_adaptive(tolerance, method)
        if self._order == 2 and m == 0:
            raise ParameterError(f"`m` must be > 0 for `order` = 2, got {m!r} (particle mass, kg).")
        if self._order == 1 and method == "symplectic_euler":
            raise ParameterError("`method` = 'symplectic_euler' needs `order` = 2 (a second-order system); got `order` = 1.")
        scheme = make_method(method)
        direct = ParticleOnLineFirstOrder(k) if self._order == 1 else ParticleOnLineSecondOrder(k, m, c)
        closed_form = takes_closed_form(direct, scheme, tolerance=tolerance)
        return ParticlePlan(self._order, k, h, m, c, scheme, tolerance, max_work, closed_form)

    # -- lifecycle -----------------------------------------------------
    def initialize(self):
        self._order = int(self.checked("order")[0])
        start = self.checked("x0", "y0", "vx0", "vy0")
        self.invalidate()
        plan = self.plan()
        fx, fy = self.checked("fx", "fy")
        state = start[:2] if self._order == 1 else start
        self.substeps = 0
        self._proposal = StepProposal()
        moved = (state, *particle_velocity(self._order, plan.k, state, fx, fy))
        problem = self._unrepresentable(moved, plan)
        if problem:
            raise ParameterError(f"the initial state {problem} (`x0`, `y0`, `vx0`, `vy0`)")
        self._take(moved)

    def advance(self, current_time, step_size):
        plan = self._plan or self.plan()
        fx, fy = self.fx, self.fy
        # finite floats, tested inline (this is every step's path); anything else goes to the checker
        if not (type(fx) is float and type(fy) is float and isfinite(fx) and isfinite(fy)):
            fx, fy = self.checked("fx", "fy")
        if plan.explicit:
            self._warn_if_unstable(plan, step_size)
        if plan.closed_form:
            prepared = plan.prepared.get(step_size)
            if prepared is None:
                if not plan.prepared:  # this plan's first step: fixed steps leave no controller memory (as advance's)
                    self._proposal = StepProposal()
                prepared = plan.prepare(step_size)
            interval, substeps = prepared
            moved = interval(self._state, fx, fy)
            if moved is None:
                substep = step_size / substeps
                raise StepFailure(f"{plan.scheme.name} produced a non-finite state within {substeps} substeps of "
                                  f"{substep:g} s{plan.stability_note(substep)}")
        else:
            moved, substeps = self._advance_stepping(plan, step_size, fx, fy)
        if not (isfinite(moved[1]) and isfinite(moved[2])):  # (every step's path: the test inline)
            raise StepFailure(f"{plan.scheme.name}'s state after {step_size:g} s {self._unrepresentable(moved, plan)}")
        # Only now, with the step complete and finite, is the state replaced.
        self._take(moved)
        self.substeps = count_output(substeps)

    def _advance_stepping(self, plan: ParticlePlan, step_size: float, fx: float, fy: float):
        """The generic path (adaptive steps, methods without a linear map): :func:`integrator.advance`."""
        dynamics = particle_dynamics(plan.order, plan.k, plan.m, plan.c, fx, fy)
        flat = np.array(self._state)
        state = flat if plan.order == 1 else SecondOrderState.from_flat(flat)
        try:
            result = advance(dynamics, state, plan.scheme, step_size, plan.h, tolerance=plan.tolerance,
                             proposal=self._proposal, max_work=plan.max_work)
        except StepFailure as failure:
            raise StepFailure(f"{failure}{plan.stability_note(plan.substep(step_size))}") from None
        self._proposal = result.proposal
        new = (result.state if plan.order == 1 else result.state.flat()).tolist()
        return (new, *particle_velocity(plan.order, plan.k, new, fx, fy)), result.substeps

    def _unrepresentable(self, moved: tuple, plan: ParticlePlan) -> str:
        """Why the outputs of ``moved`` = ``(state, vx, vy)`` cannot be given ('' when they can): order 1
        publishes the rate ``f(X) = (fx, fy - k y)``, which overflows where ``k y`` does though ``y`` is finite."""
        _, vx, vy = moved
        if isfinite(vx) and isfinite(vy):
            return ""
        if plan.order == 1:
            return (f"has a rate f(X) beyond double precision (vy = fy - k y with y = {moved[0][1]:.3g} m and `k` = "
                    f"{plan.k:g} N/m): the loads or the state are too large for the line")
        return f"has a velocity beyond double precision ({vx:.3g}, {vy:.3g}) m/s"

    def _take(self, moved: tuple) -> None:
        """The new flat state and the outputs from ``(state, vx, vy)`` (a closed form's result, or stepping's)."""
        self._state, self.vx, self.vy = moved
        state = moved[0]
        self.x, y = state[0], state[1]
        self.y, self.constraint_error = y, abs(y)

    # -- stability diagnostics (the physics: integrator.methods.stability) -------
    def _warn_if_unstable(self, plan: ParticlePlan, step_size: float):
        """Warn once per parameter setting when a method runs past its stability bound."""
        # Keyed on the parameters, not on the substep itself, which varies by
        # round-off with the host's communication step.
        key = (plan.scheme.name, plan.k, plan.h, plan.m, plan.c)
        if key == self._warned_unstable:
            return
        self._warned_unstable = key
        substep = plan.substep(step_size)
        note = plan.stability_note(substep)
        if note:
            self.warn(f"the internal step {substep:g} s is outside {plan.scheme.name}'s stability region{note}")

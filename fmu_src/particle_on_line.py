"""The ParticleOnLine FMU: the slides' particle dragged off a penalty line.

FMI plumbing only: the physics is :class:`integrator.ParticleOnLineFirstOrder`
(``order = 1``, the slides' ``X' = [fx, fy - k y]``) or
:func:`integrator.particle_on_line_scene` (``order = 2``,
``m x'' = [fx, fy] + [0, -k y] - c v``), advanced by :func:`integrator.advance`.
"""

from __future__ import annotations

import math

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Variability, Integer, Real, String

from integrator.stability import particle_stability_note
from integrator import (
    DEFAULT_MAX_WORK,
    DEFAULT_METHOD,
    METHODS,
    StepFailure,
    MassSpringSystem,
    ParticleOnLineFirstOrder,
    SecondOrderState,
    advance,
    StepProposal,
    make_method,
    particle_on_line_scene,
    substep_count,
)

from .fmu_state import InvalidState, check_proposal, check_value, float_list, proposal_fields
from .slave_support import (MAX_WORK_DESCRIPTION, TOLERANCE_DESCRIPTION, ParameterError, SafeSlave, require_max_work,
                            require_method, require_real, require_tolerance)

P, I, O = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output
FIXED, TUNABLE = Fmi2Variability.fixed, Fmi2Variability.tunable
CONTINUOUS, DISCRETE = Fmi2Variability.continuous, Fmi2Variability.discrete


class ParticleOnLine(SafeSlave):
    """A particle in the plane, a penalty force ``[0, -k y]`` and a dragging force ``[fx, fy]``."""

    author = "stiffspring"
    description = (
        "Particle on a penalty line (Baraff's implicit-methods example), integrated with "
        "linearized implicit Euler or, for comparison, explicit or symplectic Euler."
    )

    # order 1 publishes the rate f(X) = [fx, fy - k y] as the velocity, order 2 the initial velocity
    INITIAL_DEPENDENCIES = {
        "x": ("x0",),
        "y": ("y0",),
        "vx": ("order", "vx0", "fx"),
        "vy": ("order", "vy0", "fy", "k", "y0"),
        "constraint_error": ("y0",),
        "substeps": (),
    }

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.k = 1000.0
        self.h = 1e-3
        self.method = DEFAULT_METHOD
        self.tolerance = 0.0
        self.order = 1
        self.m = 1.0
        self.c = 0.0
        self.x0 = 0.0
        self.y0 = 0.0
        self.vx0 = 0.0
        self.vy0 = 0.0
        self.fx = 0.0
        self.fy = 0.0
        self.x = self.y = self.vx = self.vy = 0.0
        self.constraint_error = 0.0
        self.substeps = 0
        self.max_work = DEFAULT_MAX_WORK

        add = self.add_variable
        add(Real("k", causality=P, variability=TUNABLE, description="penalty stiffness pulling the particle onto y = 0"), unit="N/m")
        add(Real("h", causality=P, variability=TUNABLE,
                 description="internal step size (0: one step per communication step)"), unit="s")
        add(String("method", causality=P, variability=TUNABLE,
                   description="integration method: " + ", ".join(METHODS)))
        add(Real("tolerance", causality=P, variability=TUNABLE, description=TOLERANCE_DESCRIPTION), unit="1")
        add(Integer("order", causality=P, variability=FIXED,
                    description="1: first-order form X' = f (the slides'); 2: Newtonian m x'' = f - c v"))
        add(Real("m", causality=P, variability=TUNABLE, description="particle mass (order 2)"), unit="kg")
        add(Real("c", causality=P, variability=TUNABLE, description="linear damping coefficient (order 2)"), unit="N.s/m")
        add(Real("x0", causality=P, variability=FIXED, description="initial x position"), unit="m")
        add(Real("y0", causality=P, variability=FIXED, description="initial y position"), unit="m")
        add(Real("vx0", causality=P, variability=FIXED, description="initial x velocity (order 2)"), unit="m/s")
        add(Real("vy0", causality=P, variability=FIXED, description="initial y velocity (order 2)"), unit="m/s")
        add(Real("fx", causality=I, variability=CONTINUOUS, description="dragging force, x component"), unit="N")
        add(Real("fy", causality=I, variability=CONTINUOUS, description="dragging force, y component"), unit="N")
        add(Real("x", causality=O, variability=CONTINUOUS, description="particle x position"), unit="m")
        add(Real("y", causality=O, variability=CONTINUOUS, description="particle y position"), unit="m")
        add(Real("vx", causality=O, variability=CONTINUOUS,
                 description="particle x velocity (order 1: the rate f(X))"), unit="m/s")
        add(Real("vy", causality=O, variability=CONTINUOUS,
                 description="particle y velocity (order 1: the rate f(X))"), unit="m/s")
        add(Real("constraint_error", causality=O, variability=CONTINUOUS,
                 description="distance |y| from the line y = 0"), unit="m")
        add(Integer("substeps", causality=O, variability=DISCRETE,
                    description="internal steps taken in the last communication step"))
        add(Real("max_work", causality=P, variability=TUNABLE, description=MAX_WORK_DESCRIPTION), unit="1")

        self._order = 1
        self._state = None
        # Derived from the tunable parameters, rebuilt in _checked_parameters when
        # any of them changes (the one place that invalidates them).
        self._parameters_seen = None   # the raw (k, h, method, m, c) last checked
        self._checked = None           # (k, h, m, c, scheme, explicit) for them
        self._system_cache = None      # (k, m, c) -> MassSpringSystem (order 2)
        self._warned_unstable = None
        self._proposal = StepProposal()  # adaptive stepping: where the controller left off

    # -- parameters ----------------------------------------------------
    def _checked_parameters(self):
        """``(k, h, m, c, scheme, explicit, tolerance, max_work)``, re-checked and rebuilt only when a parameter changed."""
        raw = (self.k, self.h, self.method, self.m, self.c, self.tolerance, self.max_work)
        if raw != self._parameters_seen or self._checked is None:
            k, h, method, m, c = self._read_parameters()
            tolerance = require_tolerance(self.tolerance, method)
            max_work = require_max_work(self.max_work)
            scheme = make_method(method)
            explicit = scheme.explicit
            self._checked = (k, h, m, c, scheme, explicit, tolerance, max_work)
            self._parameters_seen = raw
            if self._order == 2 and (self._system_cache is None or self._system_cache[0] != (k, m, c)):
                self._system_cache = ((k, m, c), MassSpringSystem(particle_on_line_scene(k=k, m=m, c=c)))
        return self._checked

    def _read_parameters(self):
        """The tunable parameters, checked; raises ParameterError naming the culprit."""
        k = require_real("k", self.k, minimum=0.0, what=" (penalty stiffness, N/m)")
        h = require_real("h", self.h, minimum=0.0, what=" (internal step, s; 0 means one step per communication step)")
        require_method(self.method)
        m = require_real("m", self.m, minimum=0.0, strict=self._order == 2, what=" (mass, kg)")
        c = require_real("c", self.c, minimum=0.0, what=" (damping, N s/m)")
        if self._order == 1 and self.method == "symplectic_euler":
            raise ParameterError("`method` = 'symplectic_euler' needs `order` = 2 (a second-order system); got `order` = 1.")
        return k, h, self.method, m, c

    def _read_inputs(self):
        fx, fy = self.fx, self.fy
        if type(fx) is float and type(fy) is float and math.isfinite(fx) and math.isfinite(fy):
            return fx, fy  # the common case, without the formatting of require_real
        return (require_real("fx", fx, what=" (dragging force input, N)"),
                require_real("fy", fy, what=" (dragging force input, N)"))

    # -- lifecycle -----------------------------------------------------
    def initialize(self):
        if self.order not in (1, 2):
            raise ParameterError(f"`order` must be 1 or 2, got {self.order!r}.")
        self._order = int(self.order)
        start = [require_real(name, getattr(self, name), what=" (initial state)") for name in ("x0", "y0", "vx0", "vy0")]
        self._parameters_seen = self._checked = None
        k = self._checked_parameters()[0]
        fx, fy = self._read_inputs()
        if self._order == 1:
            self._state = np.array(start[:2])
        else:
            self._state = SecondOrderState(np.array(start[:2]), np.array(start[2:]))
        self.substeps = 0
        self._proposal = StepProposal()
        self._publish(self._state, ParticleOnLineFirstOrder(k, fx, fy))

    def advance(self, current_time, step_size):
        k, h, m, c, scheme, explicit, tolerance, max_work = self._checked_parameters()
        fx, fy = self._read_inputs()
        if explicit:
            self._warn_if_unstable(scheme, k, h, m, c, step_size / substep_count(step_size, h))
        # order 1 inline: building the dynamics is most of this method's own cost
        dynamics = ParticleOnLineFirstOrder(k, fx, fy) if self._order == 1 else self._system_cache[1].bind((fx, fy))
        try:
            result = advance(dynamics, self._state, scheme, step_size, h,
                             tolerance=tolerance, proposal=self._proposal, max_work=max_work)
        except StepFailure as failure:
            substep = step_size / substep_count(step_size, h)
            raise StepFailure(f"{failure}{particle_stability_note(scheme, self._order, k, m, c, substep)}") from None
        # Only now, with the step complete and finite, is the state replaced.
        self._state = result.state
        self.substeps = result.substeps
        self._proposal = result.proposal
        self._publish(result.state, dynamics)

    def _publish(self, state, dynamics):
        """The outputs from ``state``; order 1 publishes the rate of ``dynamics`` (the one just stepped) as the velocity."""
        if self._order == 1:
            self.x, self.y = state.tolist()
            self.vx, self.vy = dynamics.rate(self.y)
        else:
            self.x, self.y = state.x.tolist()
            self.vx, self.vy = state.v.tolist()
        self.constraint_error = abs(self.y)

    # -- FMU state -----------------------------------------------------
    def internal_state(self) -> dict:
        if self._state is None:
            arrays = None
        elif self._order == 1:
            arrays = {"X": self._state.tolist()}
        else:
            arrays = {"x": self._state.x.tolist(), "v": self._state.v.tolist()}
        return {"order": self._order, "state": arrays, "proposal": proposal_fields(self._proposal),
                "warned_unstable": None if self._warned_unstable is None else list(self._warned_unstable)}

    def check_internal_state(self, internal: dict):
        if set(internal) != {"order", "state", "proposal", "warned_unstable"}:
            raise InvalidState("ParticleOnLine internal state fields must be order, state, proposal, warned_unstable; "
                               f"got {sorted(internal)}")
        order = check_value("order", internal["order"], "Integer")
        proposal = StepProposal(*check_proposal(internal["proposal"]))
        if order not in (1, 2):
            raise InvalidState(f"FMU state field 'order' must be 1 or 2, got {order!r}")
        arrays = internal["state"]
        if arrays is None:
            state = None
        elif not isinstance(arrays, dict):
            raise InvalidState(f"FMU state field 'state' must be an object or null, got {arrays!r}")
        elif order == 1:
            state = np.array(float_list("X", arrays.get("X"), 2))
        else:
            state = SecondOrderState(np.array(float_list("x", arrays.get("x"), 2)),
                                     np.array(float_list("v", arrays.get("v"), 2)))
        warned = internal["warned_unstable"]
        if warned is not None and not (isinstance(warned, list) and len(warned) == 5):
            raise InvalidState(f"FMU state field 'warned_unstable' must be null or a list of 5, got {warned!r}")

        def apply():
            self._order, self._state, self._proposal = order, state, proposal
            self._warned_unstable = None if warned is None else tuple(warned)
            # derived from the parameters: rebuilt at the next step
            self._parameters_seen = self._checked = self._system_cache = None

        return apply

    # -- stability diagnostics (the physics: integrator.stability) -------
    def _warn_if_unstable(self, scheme, k, h, m, c, substep):
        """Warn once per parameter setting when a method runs past its stability bound."""
        # Keyed on the parameters, not on the substep itself, which varies by
        # round-off with the host's communication step.
        key = (scheme.name, k, h, m, c)
        if key == self._warned_unstable:
            return
        self._warned_unstable = key
        note = particle_stability_note(scheme, self._order, k, m, c, substep)
        if note:
            self.warn(f"the internal step {substep:g} s is outside {scheme.name}'s stability region{note}")


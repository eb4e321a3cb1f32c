"""The MassSpring FMU: a scene of particles and springs, dragged at its handle particle.

FMI plumbing only: scenes come from :func:`integrator.scenes.load_scene`
(``particle_on_line``, ``chain:N``, ``cloth:W`` or a JSON file), the physics
from :class:`integrator.MassSpringSystem` and :func:`integrator.advance`,
which also picks the cheapest exact solve path (reported in ``solver_path``).
"""

from __future__ import annotations


import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Variability, Integer, Real, String

from integrator import (
    DEFAULT_MAX_WORK,
    DEFAULT_METHOD,
    METHODS,
    AutoSolver,
    MassSpringSystem,
    SecondOrderState,
    StepProposal,
    advance,
    make_method,
)
from integrator.scenes import (DEFAULT_MAX_MEMORY_BYTES, MAX_CHAIN, MAX_CLOTH, load_scene, max_strain,
                               with_spring_stiffness)

from .fmu_state import InvalidState, check_proposal, float_list, proposal_fields
from .slave_support import (MAX_WORK_DESCRIPTION, TOLERANCE_DESCRIPTION, SafeSlave, require_max_work, require_method,
                            require_real, require_tolerance)

P, I, O = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output
FIXED, TUNABLE = Fmi2Variability.fixed, Fmi2Variability.tunable
CONTINUOUS, DISCRETE = Fmi2Variability.continuous, Fmi2Variability.discrete

HANDLE_OUTPUTS = ("x", "y", "z", "vx", "vy", "vz")


class MassSpring(SafeSlave):
    """Particles and springs from a scene, integrated with linearized implicit Euler by default."""

    author = "stiffspring"
    description = (
        "Mass-spring scene (particle_on_line, chain:N, cloth:W or a JSON scene file) dragged at its handle "
        "particle, integrated with linearized implicit Euler (Baraff-Witkin) on the cheapest exact solve path."
    )

    # the scene's initial state; the potential energy also from the stiffness (k) and damping-free springs
    INITIAL_DEPENDENCIES = {
        **{name: ("scene",) for name in HANDLE_OUTPUTS},
        "kinetic_energy": ("scene",),
        "potential_energy": ("scene", "k"),
        "max_strain": ("scene",),
        "substeps": (),
        "linear_iterations": (),
        "solver_path": (),
    }

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.scene = "chain:10"
        self.k = 0.0
        self.h = 1e-3
        self.method = DEFAULT_METHOD
        self.tolerance = 0.0
        self.c = 0.0
        self.fx = self.fy = self.fz = 0.0
        self.x = self.y = self.z = self.vx = self.vy = self.vz = 0.0
        self.kinetic_energy = self.potential_energy = self.max_strain = 0.0
        self.substeps = self.linear_iterations = 0
        self.solver_path = "none"
        self.max_work = DEFAULT_MAX_WORK
        self.max_memory = DEFAULT_MAX_MEMORY_BYTES / 2**20

        add = self.add_variable
        add(String("scene", causality=P, variability=FIXED,
                   description="particle_on_line, chain:N, cloth:W, or the path of a JSON scene file"))
        add(Real("k", causality=P, variability=TUNABLE,
                 description="stiffness of every spring and penalty line (0: each keeps the scene's own)"), unit="N/m")
        add(Real("h", causality=P, variability=TUNABLE,
                 description="internal step size (0: one step per communication step)"), unit="s")
        add(String("method", causality=P, variability=TUNABLE, description="integration method: " + ", ".join(METHODS)))
        add(Real("tolerance", causality=P, variability=TUNABLE, description=TOLERANCE_DESCRIPTION), unit="1")
        add(Real("c", causality=P, variability=TUNABLE,
                 description="damping of every spring, along the spring (0: each keeps the scene's own)"), unit="N.s/m")
        for axis in "xyz":
            add(Real(f"f{axis}", causality=I, variability=CONTINUOUS, description=f"dragging force on the handle, {axis}"),
                unit="N")
        for name in HANDLE_OUTPUTS:
            what = "velocity" if name.startswith("v") else "position"
            add(Real(name, causality=O, variability=CONTINUOUS, description=f"handle particle {what}, {name[-1]}"),
                unit="m/s" if name.startswith("v") else "m")
        add(Real("kinetic_energy", causality=O, variability=CONTINUOUS, description="kinetic energy of the scene"), unit="J")
        add(Real("potential_energy", causality=O, variability=CONTINUOUS,
                 description="potential energy of springs, penalty lines and gravity"), unit="J")
        add(Real("max_strain", causality=O, variability=CONTINUOUS,
                 description="largest |length - rest length| / rest length over the springs"), unit="1")
        add(Integer("substeps", causality=O, variability=DISCRETE, description="internal steps in the last communication step"))
        add(Integer("linear_iterations", causality=O, variability=DISCRETE,
                    description="linear-solver iterations in the last communication step (0 for direct solves)"))
        add(String("solver_path", causality=O, variability=DISCRETE,
                   description="solve path of the last step: closed_form, lti_power, compiled_dense, compiled_banded, "
                               "compiled_explicit (a whole interval in one compiled call), factorized_once, dense, banded, "
                               "sparse_lu, explicit, at_rest; "
                               "large scenes: cg_definite_jacobian, cg_amg_definite_jacobian (..._then_sparse_lu_... after a CG failure)"))
        add(Real("max_work", causality=P, variability=TUNABLE, description=MAX_WORK_DESCRIPTION), unit="1")
        add(Real("max_memory", causality=P, variability=FIXED,
                 description="largest memory the scene may need, MB, estimated from its particles and springs before "
                             f"it is built (default 2048: up to chain:{MAX_CHAIN}, cloth:{MAX_CLOTH})"), unit="1")

        self._setup = None            # the scene as loaded (fixed at initialization)
        self._state = None
        self._solver = AutoSolver()   # the planner's default policy, with CG's warm start (part of the state)
        # derived from (k, c): rebuilt in _system() when they change
        self._system_key = None
        self._cached_system = None
        self._proposal = StepProposal()  # adaptive stepping: where the controller left off

    # -- parameters ----------------------------------------------------
    def _checked(self):
        k = require_real("k", self.k, minimum=0.0, what=" (spring stiffness, N/m; 0 keeps the scene's)")
        h = require_real("h", self.h, minimum=0.0, what=" (internal step, s)")
        c = require_real("c", self.c, minimum=0.0, what=" (spring damping, N s/m; 0 keeps the scene's)")
        method = require_method(self.method)
        tolerance = require_tolerance(self.tolerance, method)
        drag = [require_real(f"f{axis}", getattr(self, f"f{axis}"), what=" (dragging force input, N)") for axis in "xyz"]
        return k, h, c, method, tolerance, drag, require_max_work(self.max_work)

    def _system(self, k, c):
        """The system for these parameters; the one place its derived data are invalidated."""
        if (k, c) != self._system_key:
            setup = with_spring_stiffness(self._setup, k, damping=c if c > 0 else None)
            # the planner decides the solve path, and with it whether the springs
            # need the definite Jacobian (CG's positive definite matrix)
            self._cached_system = MassSpringSystem(setup.scene)
            self._system_key = (k, c)
        return self._cached_system

    # -- lifecycle -----------------------------------------------------
    def initialize(self):
        max_memory = require_real("max_memory", self.max_memory, minimum=0.0, strict=True, what=" (MB)")
        self._setup = load_scene(self.scene, max_memory=max_memory * 2**20)
        self._system_key = self._cached_system = None
        k, h, c, method, tolerance, drag, _ = self._checked()
        system = self._system(k, c)
        self._state = system.initial_state(self._setup.positions, self._setup.velocities)
        self._proposal = StepProposal()
        self.substeps = self.linear_iterations = 0
        self.solver_path = "none"
        self._publish(system, self._state)

    def advance(self, current_time, step_size):
        k, h, c, method, tolerance, drag, max_work = self._checked()
        system = self._system(k, c)
        result = advance(system.bind(drag), self._state, make_method(method), step_size, h, solver=self._solver,
                         tolerance=tolerance, proposal=self._proposal, max_work=max_work)
        self._state, self._proposal = result.state, result.proposal
        self.substeps, self.linear_iterations = result.substeps, result.linear_iterations
        self.solver_path = result.path + ("_definite_jacobian" if system.definite_jacobian else "")
        self._publish(system, result.state)

    def _publish(self, system, state):
        handle = system.scene.handle
        self.x, self.y, self.z = state.x[3 * handle:3 * handle + 3].tolist()
        self.vx, self.vy, self.vz = state.v[3 * handle:3 * handle + 3].tolist()
        self.kinetic_energy, self.potential_energy = system.energy(state)
        self.max_strain = max_strain(system.scene, state.x.reshape(-1, 3))

    # -- FMU state -----------------------------------------------------
    def internal_state(self) -> dict:
        state = None if self._state is None else {"x": self._state.x.tolist(), "v": self._state.v.tolist()}
        # CG's warm start decides the next solution's round-off: part of the state
        warm = self._solver.previous_solution
        return {"state": state, "warm_start": None if warm is None else warm.tolist(),
                "proposal": proposal_fields(self._proposal)}

    def check_internal_state(self, internal: dict):
        if set(internal) != {"state", "warm_start", "proposal"}:
            raise InvalidState(f"MassSpring internal state fields must be state, warm_start, proposal; got {sorted(internal)}")
        proposal = StepProposal(*check_proposal(internal["proposal"]))
        warm = internal["warm_start"]
        if warm is not None:
            if not isinstance(warm, list):
                raise InvalidState(f"FMU state field 'warm_start' must be a list or null, got {type(warm).__name__}")
            warm = np.array(float_list("warm_start", warm, len(warm)))
        arrays = internal["state"]
        if arrays is None:
            state = None
        else:
            if not isinstance(arrays, dict) or self._setup is None:
                raise InvalidState("FMU state 'state' needs an initialized instance with the same scene")
            ndof = self._setup.positions.size
            state = SecondOrderState(np.array(float_list("x", arrays.get("x"), ndof)),
                                     np.array(float_list("v", arrays.get("v"), ndof)))

        def apply():
            self._state, self._proposal = state, proposal
            self._solver.previous_solution = warm
            self._system_key = self._cached_system = None  # derived: rebuilt at the next step

        return apply

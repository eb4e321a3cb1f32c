"""The MassSpring FMU: a scene of particles and springs, dragged at its handle particle.

FMI plumbing only: scenes come from :func:`integrator.model.builders.load_scene`
(``particle_on_line``, ``chain:N``, ``cloth:W`` or a JSON file), the physics
from :class:`integrator.MassSpringSystem` and :func:`integrator.advance`,
which also picks the cheapest exact solve path (reported in ``solver_path``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

from math import isfinite, isnan

import numpy as np

from integrator import Advancer, AutoSolver, MassSpringSystem, SolvePath, StepProposal, make_method
from integrator.stepping.execute import observables
from integrator.model.builders import DEFAULT_MAX_MEMORY_BYTES, MAX_CHAIN, MAX_CLOTH, load_scene, with_spring_stiffness

from .declarations import (CONTINUOUS, DISCRETE, FIXED, LTI_HISTORY_FIELD, PROPOSAL_FIELD, TUNABLE, Input,
                           ObservedOutput, Output, Parameter, ParameterError, StateField, count_output, nullable, real,
                           second_order_state_field, solve_memory_field, vector_field)
from .fmu_state import STATE_VERSION, InvalidState, byte_limit
from .recording import Recorder, RecordingError
from .slave_support import (TERMINATED, SafeSlave, max_work_parameter, method_parameter, require_adaptive,
                            step_parameter, tolerance_parameter)

HANDLE_OUTPUTS = ("x", "y", "z", "vx", "vy", "vz")
#: The outputs computed from the whole scene's state, only when read (ObservedOutput).
SCENE_OUTPUTS = ("kinetic_energy", "potential_energy", "max_strain")
#: ``solver_path`` names the definite spring Jacobian, which the plan takes where the scene is solved by CG.
DEFINITE_JACOBIAN_SUFFIX = "_definite_jacobian"

#: ``solver_path_code``: each ``solver_path`` value's Integer code (fmpy records no String output).
#: The numbers are part of the FMU's interface, kept in this table rather than derived from
#: SolvePath's order (a path added or reordered there would renumber every later one): a new path
#: takes the next free number, and a path retired from SolvePath keeps its entry, so that old FMU
#: states still decode. tests/test_fmu_solve_path_code.py pins the numbers.
SOLVE_PATH_CODES = {
    "none": 0,  # before the first step
    "closed_form": 1,
    "lti_power": 2,
    "explicit": 3,
    "at_rest": 4,
    "dense": 5,
    "banded": 6,
    "sparse_lu": 7,
    "factorized_once": 8,
    "cg": 9,
    "cg_amg": 10,
    "cg_then_sparse_lu": 11,
    "cg_amg_then_sparse_lu": 12,
    "compiled_dense": 13,
    "compiled_banded": 14,
    "compiled_block_tridiagonal": 15,
    "compiled_cg": 16,
    "compiled_explicit": 17,
}
#: Added to the path's code where ``solver_path`` ends in DEFINITE_JACOBIAN_SUFFIX: a decimal digit
#: of its own (116 is compiled_cg with the definite Jacobian), read as ``code // 100`` and ``code % 100``;
#: a flag rather than a code per combination, so a new path needs one entry, not two.
DEFINITE_JACOBIAN_CODE = 100


@functools.cache
def reported_path(path: str, definite_jacobian: bool) -> tuple[str, int]:
    """``(solver_path, solver_path_code)`` of an interval's path (:attr:`AdvanceResult.path`) taken with or without
    the definite Jacobian (a few paths: worked out once each, not at every communication step)."""
    solver_path = path + (DEFINITE_JACOBIAN_SUFFIX if definite_jacobian else "")
    return solver_path, solve_path_code(solver_path)


def solve_path_code(solver_path: str) -> int:
    """The ``solver_path_code`` of a ``solver_path`` value; KeyError for a value not in :data:`SOLVE_PATH_CODES`."""
    path = solver_path.removesuffix(DEFINITE_JACOBIAN_SUFFIX)
    if path == solver_path:
        return SOLVE_PATH_CODES[path]
    if path == "none":  # (no step, no Jacobian)
        raise KeyError(solver_path)
    return SOLVE_PATH_CODES[path] + DEFINITE_JACOBIAN_CODE


def solver_path_of_code(code: int) -> str:
    """The ``solver_path`` a ``solver_path_code`` stands for (what a script reading fmpy's results decodes with)."""
    paths = {number: path for path, number in SOLVE_PATH_CODES.items()}
    definite, number = divmod(code, DEFINITE_JACOBIAN_CODE)
    if number not in paths or definite not in (0, 1) or (definite and number == SOLVE_PATH_CODES["none"]):
        raise ValueError(f"`solver_path_code` = {code!r} is not a code of this FMU; see docs/scenes.md, Solve path codes")
    return paths[number] + (DEFINITE_JACOBIAN_SUFFIX if definite else "")


def _code_description() -> str:
    listed = ", ".join(f"{number} {path}" for path, number in SOLVE_PATH_CODES.items())
    return (f"solver_path as a number, for hosts that record no String outputs (fmpy): {listed}; "
            f"plus {DEFINITE_JACOBIAN_CODE} with {DEFINITE_JACOBIAN_SUFFIX} (see docs/scenes.md, Solve path codes)")


def _scene_dofs(instance) -> int:
    if instance._setup is None:
        raise InvalidState("FMU state 'state' needs an initialized instance with the same scene")
    return instance._setup.positions.size


def _free_dofs(instance) -> int:
    """The dofs the scene's solves have (not pinned, not driven by a motion port)."""
    _scene_dofs(instance)  # (initialized, with the same scene)
    scene = instance._setup.scene
    return int(np.count_nonzero(~np.repeat(scene.prescribed, scene.dim)))


class MassSpringPlan(NamedTuple):
    """What the parameters decide, checked once per change (each communication step's plan is the
    system's own, kept by :func:`integrator.stepping.plan.plan` where it reads nothing else)."""

    h: float
    scheme: object
    tolerance: float
    max_work: float
    system: MassSpringSystem
    #: every communication step's advance with these settings (keeps what it planned once)
    advance: Advancer


class MassSpring(SafeSlave):
    """Particles and springs from a scene, dragged at the handle particle, integrated by the method that
    `method` names (linearized implicit Euler by default) on the cheapest exact solve path."""

    author = "stiffspring"
    description = (
        "Mass-spring scene (particle_on_line, chain:N, cloth:W or a JSON scene file) dragged at its handle "
        "particle, integrated by the method the `method` parameter chooses (default: linearized implicit Euler, "
        "Baraff-Witkin) on the cheapest exact solve path."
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
        "solver_path_code": (),
    }

    scene = Parameter("String", FIXED, "chain:10", "particle_on_line, chain:N, cloth:W, or the path of a JSON scene file")
    k = Parameter("Real", TUNABLE, 0.0, "stiffness of every spring and penalty line (0: each keeps the scene's own)",
                  unit="N/m", check=real(minimum=0.0))
    h = step_parameter()
    method = method_parameter()
    tolerance = tolerance_parameter()
    c = Parameter("Real", TUNABLE, 0.0, "damping of every spring, along the spring (0: each keeps the scene's own)",
                  unit="N.s/m", check=real(minimum=0.0))
    fx = Input("Real", 0.0, "dragging force on the handle, x", unit="N")
    fy = Input("Real", 0.0, "dragging force on the handle, y", unit="N")
    fz = Input("Real", 0.0, "dragging force on the handle, z", unit="N")
    x = Output("Real", CONTINUOUS, "handle particle position, x", unit="m")
    y = Output("Real", CONTINUOUS, "handle particle position, y", unit="m")
    z = Output("Real", CONTINUOUS, "handle particle position, z", unit="m")
    vx = Output("Real", CONTINUOUS, "handle particle velocity, x", unit="m/s")
    vy = Output("Real", CONTINUOUS, "handle particle velocity, y", unit="m/s")
    vz = Output("Real", CONTINUOUS, "handle particle velocity, z", unit="m/s")
    kinetic_energy = ObservedOutput("Real", CONTINUOUS, "kinetic energy of the scene", unit="J")
    potential_energy = ObservedOutput("Real", CONTINUOUS, "potential energy of springs, penalty lines and gravity",
                                      unit="J")
    max_strain = ObservedOutput("Real", CONTINUOUS, "largest |length - rest length| / rest length over the springs",
                                unit="1")
    substeps = Output("Integer", DISCRETE, "internal steps in the last communication step")
    linear_iterations = Output("Integer", DISCRETE,
                               "linear-solver iterations in the last communication step (0 for direct solves)")
    solver_path = Output("String", DISCRETE,
                         "solve path of the last step (compiled_...: a whole interval in one compiled call): "
                         + ", ".join(path.value for path in SolvePath)
                         + f"; with {DEFINITE_JACOBIAN_SUFFIX} appended where the springs take CG's definite Jacobian; "
                         "none before the first step",
                         default="none")
    max_work = max_work_parameter()
    max_memory = Parameter("Real", FIXED, DEFAULT_MAX_MEMORY_BYTES / 2**20,
                           "largest memory the scene may need, estimated from its particles and springs before "
                           f"it is built (2048 allows up to chain:{MAX_CHAIN}, cloth:{MAX_CLOTH})", unit="MiB",
                           check=real(minimum=0.0, strict=True), added_in_state_version=4)
    # (declared last: a variable's place is its value reference, which hosts and older states know)
    solver_path_code = Output("Integer", DISCRETE, _code_description(), added_in_state_version=6)
    record = Parameter("String", FIXED, "",
                       "file the FMU writes every particle's position and velocity to, at the initial state and "
                       "after each communication step, with the scene's springs and pinned particles once "
                       "('': no recording; see docs/scenes.md, Recording and animating a run)",
                       added_in_state_version=7)

    INTERNAL_STATE = (
        StateField("state", "_state", nullable(second_order_state_field(_scene_dofs))),
        # CG's warm start decides the next solution's round-off: part of the state
        StateField("warm_start", "_solver.previous_solution", nullable(vector_field(_scene_dofs))),
        StateField("proposal", "_proposal", PROPOSAL_FIELD),
        # which intervals were stepped before: it decides when the matrix power starts
        StateField("lti_history", "_interval_history", LTI_HISTORY_FIELD, added_in_state_version=5, missing=[]),
        # CG's last solutions, which the next communication step's first solves start from and are measured by
        StateField("solve_memory", "_solve_memory", nullable(solve_memory_field(_free_dofs)), added_in_state_version=8),
    )

    STATE_FIELD = "state"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._setup = None            # the scene as loaded (fixed at initialization)
        self._loaded_scene = None     # the `scene` it was loaded from
        self._loaded_with = None      # (`scene`, `max_memory`) it was loaded with
        self._state = None
        self._solver = AutoSolver()   # the default policy, with CG's warm start (part of the state)
        self._system_key = None       # (k, c) of _cached_system, which the plan reuses while they are unchanged
        self._cached_system = None
        self._proposal = StepProposal()  # adaptive stepping: where the controller left off
        self._solve_memory = None  # CG's last solutions (AdvanceResult.solve_memory), for the next step's solves
        self._restored_history = None  # a restored interval history, given to the system at the next plan
        self._published = None  # (system, state, plan) published last, which the SCENE_OUTPUTS are computed from
        self._recorder = None  # the recording `record` names (None: no recording; nothing is paid per step)
        self._handle = None  # the particle fx, fy, fz drag (see _handle_of)

    @property
    def _interval_history(self) -> set:
        """The intervals the system was stepped over before (plain keys; see integrator.stepping.plan.Plan)."""
        if self._restored_history is not None:
            return self._restored_history
        return set() if self._cached_system is None else self._cached_system.interval_history

    @_interval_history.setter
    def _interval_history(self, history: set) -> None:
        self._restored_history = history

    # -- the plan: parameters checked once per change --------------------
    def make_plan(self) -> MassSpringPlan:
        k, h, c, method, tolerance, max_work = self.checked("k", "h", "c", "method", "tolerance", "max_work")
        require_adaptive(tolerance, method)
        if (k, c) != self._system_key:
            setup = with_spring_stiffness(self._setup, k, damping=c if c > 0 else None)
            # each step's plan decides the solve path, and with it whether the
            # springs need the definite Jacobian (CG's positive definite matrix)
            self._cached_system = MassSpringSystem(setup.scene)
            self._system_key = (k, c)
        if self._restored_history is not None:  # (after a rebuild: the history belongs to the restored parameters)
            self._cached_system.interval_history = set(self._restored_history)
            self._restored_history = None
        scheme, system = make_method(method), self._cached_system
        advancer = Advancer(system, scheme, h, tolerance=tolerance, solver=self._solver, max_work=max_work)
        return MassSpringPlan(h, scheme, tolerance, max_work, system, advancer)

    def state_byte_limit(self) -> int:
        return byte_limit(0 if self._setup is None else self._setup.positions.size)

    def check_restored_variables(self, variables: dict) -> None:
        # the positions belong to the scene this instance loaded (a scene of the same size would pass the shapes)
        if self._setup is not None and variables.get("scene", self._loaded_scene) != self._loaded_scene:
            raise InvalidState(f"FMU state of `scene` = {variables['scene']!r} cannot be restored into an instance "
                               f"initialized with `scene` = {self._loaded_scene!r}")
        # the code is the path's (a state before version 6 has no code: it is derived on restoring)
        path = variables.get("solver_path", self.solver_path)
        try:
            code = solve_path_code(path)
        except KeyError:
            raise InvalidState(f"FMU state variable 'solver_path' = {path!r:.80} is not a solve path of this FMU "
                               f"(valid: {', '.join(SOLVE_PATH_CODES)}, each path also with {DEFINITE_JACOBIAN_SUFFIX})") from None
        if variables.get("solver_path_code", code) != code:
            raise InvalidState(f"FMU state variable 'solver_path_code' = {variables['solver_path_code']!r} is not the "
                               f"code of its 'solver_path' = {path!r} ({code})")

    def check_internal_state(self, internal: dict, version: int = STATE_VERSION):
        if self._handle is None:  # (set last by a successful initialization: the instance's scene is not whole)
            raise InvalidState("the instance is not initialized (its initialization was refused or not taken): "
                               "initialize it with values it accepts, then restore the state")
        apply = super().check_internal_state(internal, version)
        # `record` is where this instance writes, fixed at its initialization, not part of the run's
        # physics: a state (perhaps of an instance that recorded elsewhere, or not at all) leaves it
        record = self.record

        def apply_with_code():
            apply()
            # (the variables are restored by now; check_restored_variables checked that the path has a code)
            self.solver_path_code = solve_path_code(self.solver_path)
            self.record = record
            self._record_restored()

        return apply_with_code

    def _record_restored(self) -> None:
        """Record the restored state at its time: the frames at and after it go (see fmu_src.recording)."""
        recorder = self._recorder
        # (a state of format 2 or 3 has no time: the next step's frame replaces what it must)
        if recorder is None or recorder.closed or self._state is None or self._time is None or isnan(self._time):
            return
        try:
            recorder.write(self._time, self._state.x, self._state.v)
        except RecordingError as error:
            # (the restore cannot be refused any more: every later step is, so the file has no gap)
            self._refusal = f"recording stopped: {error}"
            self.report_error(self._refusal)

    # -- lifecycle -----------------------------------------------------
    def initialize(self):
        (max_memory,) = self.checked("max_memory")
        loaded = (self.scene, max_memory)
        # (initialized again in initialization mode after an input was set, for a host that reads
        # there: the same scene is not loaded and built twice; chain:485888 takes 18 s)
        if self._setup is None or self._loaded_with != loaded:
            self._setup = load_scene(self.scene, max_memory=max_memory * 2**20)
            self._system_key = self._cached_system = None  # another scene: the system is rebuilt
        self._loaded_scene, self._loaded_with = self.scene, loaded
        self._restored_history = None
        self.invalidate()
        system = self.plan().system
        self._handle = self._handle_of(system.scene)
        self._state = self.start_state(system, system.initial_state(self._setup.positions, self._setup.velocities))
        self._proposal, self._solve_memory = StepProposal(), None
        self.substeps = self.linear_iterations = 0
        self.solver_path = "none"
        self.solver_path_code = solve_path_code(self.solver_path)
        self.loads(system)  # (the inputs checked: a bad one refuses the initialization)
        self._publish(system, self._state)
        self._start_recording()

    def _handle_of(self, scene) -> int:
        """The particle fx, fy, fz drag and x .. vz publish: the scene's handle, or its first force port."""
        if scene.handle is not None:
            return scene.handle
        loaded = scene.loaded_particles
        if not loaded.size:
            raise ParameterError(f"`scene` = {self.scene!r:.200} has no handle or force port for fx, fy, fz to drag; "
                                 "export a scene with ports as its own FMU (stiffspring build --scene FILE --name NAME)")
        return int(loaded[0])

    def loads(self, system):
        """The force on each of the scene's loaded particles (fx, fy, fz on the handle; the other force
        ports of a scene with ports get none here), checked."""
        drag = fx, fy, fz = self.fx, self.fy, self.fz
        # finite floats, tested inline (this is every step's path); anything else goes to the checker
        # (a sum of finite forces that overflows goes there too, and passes)
        if not (type(fx) is float and type(fy) is float and type(fz) is float and isfinite(fx + fy + fz)):
            drag = self.checked("fx", "fy", "fz")
        loaded = system.loaded_particles
        if loaded.size == 1:
            return drag
        forces = np.zeros((loaded.size, 3))
        forces[np.flatnonzero(loaded == self._handle)] = drag
        return forces

    def start_state(self, system, state):
        """The state a communication step starts from: ``state``, with what the inputs prescribe (subclasses)."""
        return state

    def _start_recording(self) -> None:
        """Write the scene and the initial state to `record` (a new file per initialization), unless it is ''."""
        if self._recorder is not None:  # (initialized again in initialization mode, or after a reset)
            self._recorder.close()
            self._recorder = None
        if self.record == "":
            return
        if not isinstance(self.record, str):
            raise ParameterError(f"`record` must be a file name or '', got {self.record!r:.80}")
        if not self.record.strip() or any(ord(character) < 32 or ord(character) == 127 for character in self.record):
            # (issue 26: " ", a tab and "point\x01" made files of those names in the host's working directory)
            raise ParameterError(f"`record` must be a file name or '', got {self.record!r:.80}: blank, or with a "
                                 "control character")
        recorder = Recorder(self.record, self._setup.scene, start_time=self._start_time,
                            meta={"model": type(self).__name__, "scene": self.scene})
        try:
            recorder.open()
            recorder.write(self._start_time, self._state.x, self._state.v)
        except RecordingError as error:
            recorder.close()
            raise ParameterError(str(error)) from None
        self._recorder = recorder

    def terminate(self):
        super().terminate()
        if self._phase is TERMINATED and self._recorder is not None:
            self._recorder.close()  # (every frame is on disk already: flushed as it was written)

    def advance(self, current_time, step_size):
        plan = self._plan or self.plan()
        system = plan.system
        drag = self.loads(system)
        start = self.start_state(system, self._state)
        result = plan.advance(start, drag, step_size, self._proposal, self._solve_memory)
        if result.rejected_steps and not result.plan.adaptive:
            # (an adaptive controller rejects steps as its work; a fixed step redone is the guard's)
            self.warn(f"{plan.scheme.name} at h = {plan.h:g} s: {result.rejected_steps} step(s) of the communication "
                      f"step at t = {current_time:g} s were not physical (energy or linearization check) and were "
                      "corrected (implicit Euler: one Newton iteration) or else redone in halves; a smaller `h` "
                      "avoids the extra work")
        if self._recorder is not None:  # (before anything changes: a frame that cannot be written refuses the step)
            try:
                self._recorder.write(current_time + step_size, result.state.x, result.state.v)
            except RecordingError as error:
                raise ParameterError(str(error)) from None
        self._state, self._proposal, self._solve_memory = result.state, result.proposal, result.solve_memory
        self.substeps, self.linear_iterations = count_output(result.substeps), count_output(result.linear_iterations)
        self.solver_path, self.solver_path_code = reported_path(result.path, result.plan.definite_jacobian)
        self._publish(system, result.state, result.plan, (start, step_size, drag))

    def _publish(self, system, state, plan=None, step=None):
        """Set the outputs from ``state``, reached by ``plan`` over ``step`` = (start state, H, loads)
        (both None for the initial state)."""
        handle = self._handle
        self.x, self.y, self.z = state.x[3 * handle:3 * handle + 3].tolist()
        self.vx, self.vy, self.vz = state.v[3 * handle:3 * handle + 3].tolist()
        self._publish_scene(system, state, plan)

    def _publish_scene(self, system, state, plan):
        """Forget the scene outputs of the state published before (computed when read: observe)."""
        self._published = system, state, plan
        values = self.__dict__
        for name in SCENE_OUTPUTS:  # (computed when read: observe)
            values.pop(name, None)

    def observe(self):
        """Set the scene outputs from the state published last (ObservedOutput: when a host reads one)."""
        self.kinetic_energy, self.potential_energy, self.max_strain = observables(*self._published)

"""FMI plumbing shared by stiffspring's pythonfmu slaves.

pythonfmu turns any exception escaping a slave method into ``fmi2Fatal``,
after which every call on the instance (``fmi2FreeInstance`` included) has
been seen to segfault the host. So this base class

* never lets an exception escape ``exit_initialization_mode`` or ``do_step``:
  a refusal is logged and ``do_step`` returns ``False`` (``fmi2Discard``,
  which fmpy and libcosim treat as a clean stop at the last good time), its
  message with status fmi2Discard in ``logStatusDiscard``;
* overrides pythonfmu's ``set_*``/``get_*``, which raise (so go fatal) on an
  unknown value reference or one of another type: such a call is refused
  whole with a logged error naming the reference, the instance unchanged.
  pythonfmu returns fmi2OK from a set or get that did not raise; the FMU's
  binary (native/python_loader.c) returns fmi2Error for a call that logged
  an error, and the refusal also stands in the way of every later step until
  ``fmi2Reset``: a host that ignores the status cannot run on with a value it
  believes it set;
* follows the FMI 2 state machine (instantiated, initialization mode, step
  complete, terminated): fmi2SetupExperiment and fmi2EnterInitializationMode
  once before initialization, fmi2ExitInitializationMode once after the
  latter, fmi2DoStep and fmi2Terminate only in step complete; a host sets
  parameters and inputs before initialization, then inputs and tunable
  parameters, never an output, nothing after fmi2Terminate. A call outside
  it is refused as a bad reference is (below). Gets are answered in every
  state (a host may read start values before initializing);
* tracks the communication point: a ``fmi2DoStep`` from another time than the
  instance's (the end of its last step, the start time, or a restored FMU
  state's time) is refused, as the FMI Reference FMUs do;
* leaves valid setters as plain attribute stores: values are checked where
  they are used;
* reports every refusal twice: through the FMI logger (seen when the host
  enables logging) and through Python's ``logging`` (printed on stderr by
  Python's last-resort handler when the host configured none), so a user who
  runs ``fmpy simulate`` without debug logging still learns why it stopped;
* writes what pythonfmu's model description lacks and ``fmpy validate``
  demands: explicit variabilities, units (with ``UnitDefinitions``) and
  ``ModelStructure/InitialUnknowns``; and each output's true
  ``dependencies`` (none during stepping: outputs are sampled at the end of a
  step, so a master finds no algebraic loop; for the initial values, what the
  slave's ``INITIAL_DEPENDENCIES`` declares).
"""

from __future__ import annotations

import atexit
import ctypes
from functools import partial
import logging
import math
import sys
from pathlib import Path
from typing import NamedTuple
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from integrator import ADAPTIVE_METHODS, DEFAULT_MAX_WORK, DEFAULT_METHOD, METHODS, StepFailure
from integrator.model.builders import SceneError

from . import fmu_state
from .declarations import (TUNABLE, Parameter, ParameterError, StateField, Variable, attribute, declared_variables,
                           one_of, read_fields, real, require_real, write_fields)

LOGGER = logging.getLogger("stiffspring.fmu")

# The FMI 2 co-simulation states an instance is in (FMI 2.0.4 section 4.2.4, as the Reference
# FMUs' ``ASSERT_STATE`` masks read them). fmi2Reset needs none: pythonfmu makes a new Python
# instance. stepFailed is not kept apart: a refused step leaves the state as it was, so a host
# may restore a saved state or retry, and stays in step complete.
INSTANTIATED, INITIALIZATION_MODE, STEP_COMPLETE, TERMINATED = (
    "instantiated", "initialization mode", "step complete", "terminated")

#: SI base-unit exponents (and a factor where one is needed) of every unit the slaves use (FMI 2.0 BaseUnit).
UNIT_DEFINITIONS = {
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "s": {"s": 1},
    "kg": {"kg": 1},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N/m": {"kg": 1, "s": -2},
    "N.s/m": {"kg": 1, "s": -1},
    "N.s": {"kg": 1, "m": 1, "s": -1},
    "rad": {"rad": 1},
    "J": {"kg": 1, "m": 2, "s": -2},
    "1": {},  # dimensionless
    # memory (max_memory): FMI 2.0 has no base unit for information, so a byte counts as dimensionless
    # and a mebibyte is 2**20 of them (load_scene takes max_memory * 2**20 bytes)
    "MiB": {"factor": 2**20},
}


def hold_loader_reference(module_globals: dict) -> None:
    """Give the slave module's namespace one more reference; call from the slave module's top level.

    pythonfmu 0.7.0's loader (``findClass`` in its C++ export library) runs
    the slave module's source with the module's ``__dict__`` as globals and
    then ``Py_DECREF``s that dict, although ``PyModule_GetDict`` returned a
    borrowed reference. Once per instantiation the dict loses a reference it
    never had; for a module without functions (whose ``__globals__`` would
    hold it) the second instance found a freed namespace ("module has no
    attribute 'ParticleOnLine'") and later ones could crash. The loader runs
    the module's code just before that decrement, so a call from the module's
    top level adds the reference that is about to be taken away: the count
    stays balanced however many instances are made.
    """
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(module_globals))


#: Library copies whose exit-time finalizer is already registered (by path).
_EXIT_GUARDED: dict[str, ctypes.CDLL] = {}


def guard_library_exit(resources: str | None, model_identifier: str) -> None:
    """Release pythonfmu's interpreter guard early, at Python exit, to avoid a double free.

    pythonfmu 0.7.0's export library keeps a static ``std::shared_ptr<PyState>``
    and also resets it from an ``__attribute__((destructor))`` function. At
    process exit the C++ static destructor frees the PyState first; the
    destructor function then releases the already-destroyed shared_ptr again
    (valgrind: "Invalid read of size 4 ... inside a block of size 128 free'd",
    in ``finalizePythonInterpreter``). The decrement lands in freed memory and,
    in about 5% of ``fmpy simulate`` runs here, corrupted the heap: the host
    aborted at exit with "corrupted double-linked list". Calling the library's
    exported ``finalizePythonInterpreter`` from an ``atexit`` handler (which
    Python runs before the C exit handlers) empties the shared_ptr while it is
    still valid, so both later releases find it empty. The library is opened by
    path now, while the FMU's folder still exists (fmpy deletes it after a run).
    Where build_fmu.py put its native loader in front of the library (Linux with
    a C compiler), the loader does this itself with C's ``atexit``, which also
    runs in hosts that never finalize Python; the loader exports no
    ``finalizePythonInterpreter``, so this function then finds nothing to register.
    """
    if not resources:
        return
    suffix = {"win32": ".dll", "darwin": ".dylib"}.get(sys.platform, ".so")
    binaries = Path(resources).parent / "binaries"
    for library in binaries.glob(f"*/{model_identifier}{suffix}"):
        key = str(library.resolve())
        if key in _EXIT_GUARDED:
            continue
        try:
            handle = ctypes.CDLL(key)
            finalizer = handle.finalizePythonInterpreter
        except (OSError, AttributeError):  # another platform's binary, or a pythonfmu without the bug
            continue
        _EXIT_GUARDED[key] = handle
        atexit.register(finalizer)


#: A ``fmi2DoStep`` may start this far (relative to the time and the step) from the
#: instance's time: round-off of the host's time arithmetic, such as fmpy's steps of
#: 0.009999999999999995 s or libcosim's integer nanoseconds, not another point.
COMMUNICATION_POINT_TOLERANCE = 1e-9

#: What a refused get returns in place of each value, by FMI type.
PLACEHOLDERS = {"Real": math.nan, "Integer": 0, "Boolean": False, "String": ""}


#: The variables both physics models share, declared once here (each model calls these in its class body).
def step_parameter() -> Parameter:
    return Parameter("Real", TUNABLE, 1e-3, "internal step size (0: one step per communication step)", unit="s",
                     check=real(minimum=0.0))


def method_parameter(note: str = "") -> Parameter:
    """``note``: what the model adds about the methods (the particle: which need order 2)."""
    return Parameter("String", TUNABLE, DEFAULT_METHOD,
                     "integration method: " + ", ".join(METHODS) + note + " (see docs/methods.md)",
                     check=one_of(METHODS, what="method"))


def tolerance_parameter() -> Parameter:
    return Parameter("Real", TUNABLE, 0.0,
                     "error tolerance per internal step, absolute and relative on every position and velocity "
                     "(0: fixed steps of h; above 0: adaptive steps, h the largest; methods: "
                     + ", ".join(ADAPTIVE_METHODS) + "; extrapolated_euler also chooses its order)", unit="1",
                     check=real(minimum=0.0), label="error tolerance per internal step")


def max_work_parameter() -> Parameter:
    return Parameter("Real", TUNABLE, DEFAULT_MAX_WORK,
                     "most work one communication step may take substep by substep, in units of "
                     "substeps x (unknowns + 30) x the method's solves per step, / 50 on the compiled paths, plus "
                     "each conjugate-gradient iteration's (nonzeros + 6 unknowns) / 1000; the closed-form and "
                     "matrix-power paths are exempt (see docs/fmus.md, The work limit)",
                     unit="1", check=real(minimum=0.0, strict=True), added_in_state_version=4,
                     label="work units per communication step, see its description")


def require_adaptive(tolerance: float, method: str) -> None:
    """Refuse a ``tolerance`` above 0 (adaptive steps) for a ``method`` without an error estimate."""
    if tolerance > 0 and method not in ADAPTIVE_METHODS:
        raise ParameterError(
            f"`tolerance` = {tolerance!r} asks for adaptive steps, but `method` = {method!r} has no error estimate; "
            f"use `tolerance` = 0 or one of: {', '.join(ADAPTIVE_METHODS)}.")


class SafeSlave(Fmi2Slave):
    """A pythonfmu slave that refuses bad input instead of failing fatally.

    Subclasses implement :meth:`initialize` (check parameters, set up the
    state) and :meth:`advance` (one communication step); both may raise
    :class:`ParameterError` or any other exception, which becomes a logged
    refusal. :meth:`advance` must only change the instance's state once the
    step has succeeded.
    """

    #: Output name -> the inputs and parameters its initial value (after
    #: fmi2ExitInitializationMode) depends on; every output must be declared.
    INITIAL_DEPENDENCIES: dict[str, tuple[str, ...]] = {}

    #: The internal state fields (see :mod:`fmu_src.declarations`), generic in serialization and checks.
    INTERNAL_STATE: tuple[StateField, ...] = ()
    #: The internal field that is null exactly while the instance is not initialized (None: no such field).
    STATE_FIELD: str | None = None

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._plan = None  # what the parameters decide, prepared by make_plan(); a parameter set forgets it
        self._units: dict[str, str] = {}
        self._refusal: str | None = None
        self._rejected_call: str | None = None  # a refused set/get: every later step is refused too
        self._restore_refused: str | None = None  # why the last fmi2SetFMUstate left the instance as it was
        self._start_time = 0.0
        self._time: float | None = None  # the communication point; None until initialized
        self._phase = INSTANTIATED  # the FMI state (changed by the lifecycle calls only, not by a restored state)
        # in initialization mode: (the parameters and inputs an initialization was made with, its error or None)
        self._initialized_with: tuple | None = None
        self._accessors_by_type: tuple[dict, dict] | None = None  # see _typed_accessors
        self._settable_by_phase: dict[str, dict[str, dict]] = {}  # see _settable
        guard_library_exit(self.resources, type(self).__name__)
        for variable in self.declared():
            self.__dict__[variable.name] = variable.default
            # C-level accessors (pythonfmu's default is a lambda calling getattr: twice the cost per value)
            registered = variable.pythonfmu_variable(getter=partial(getattr, self, variable.name),
                                                     setter=partial(setattr, self, variable.name))
            self.add_variable(registered, unit=variable.unit)

    # -- declared variables and the step plan --------------------------
    @classmethod
    def declared(cls) -> tuple[Variable, ...]:
        """The class's variable declarations, in registration order."""
        return cls._declarations()[0]

    @classmethod
    def _declarations(cls) -> tuple[tuple[Variable, ...], dict[str, Variable]]:
        found = cls.__dict__.get("_declared")
        if found is None:
            declared = declared_variables(cls)
            found = cls._declared = (declared, {variable.name: variable for variable in declared})
        return found

    def checked(self, *names: str) -> list:
        """The named variables' values checked by their declarations (ParameterError naming the first bad one)."""
        by_name = self._declarations()[1]
        return [by_name[name].check(getattr(self, name)) for name in names]

    def invalidate(self) -> None:
        """Forget everything derived from the parameters (the plan); rebuilt at the next step."""
        self._plan = None

    def plan(self):
        """The step plan for the current parameters, prepared by :meth:`make_plan` when they changed."""
        plan = self._plan
        if plan is None:
            plan = self._plan = self.make_plan()
        return plan

    def make_plan(self):
        """Check the parameters and prepare what every step needs (subclasses; the default has nothing)."""
        return ()

    # -- model description ---------------------------------------------
    def add_variable(self, var, *, unit: str | None = None):
        """Register ``var`` (which must carry a description and a variability) with its unit."""
        if var.description is None or var.variability is None:
            raise TypeError(f"variable {var.name!r} needs a description and an explicit variability")
        if unit is not None:
            if unit not in UNIT_DEFINITIONS:
                raise KeyError(f"unit {unit!r} of {var.name!r} is not in UNIT_DEFINITIONS")
            self._units[var.name] = unit
        self.register_variable(var)
        self._accessors_by_type = None
        self._settable_by_phase = {}

    def to_xml(self, model_options=None) -> Element:
        root = super().to_xml(model_options or {})
        used_units = sorted(set(self._units.values()))
        if used_units:
            units = Element("UnitDefinitions")
            for unit in used_units:
                SubElement(SubElement(units, "Unit", name=unit), "BaseUnit",
                           {k: str(v) for k, v in UNIT_DEFINITIONS[unit].items()})
            # FMI 2.0 orders UnitDefinitions right after the CoSimulation element.
            position = list(root).index(root.find("CoSimulation")) + 1
            root.insert(position, units)
        for node in root.find("ModelVariables"):
            unit = self._units.get(node.get("name"))
            if unit is not None:
                node.find("Real").set("unit", unit)
        structure = root.find("ModelStructure")
        initial_unknowns = [
            index for index, var in enumerate(self.vars.values(), start=1)
            if var.causality == Fmi2Causality.output and var.initial in (None, Fmi2Initial.calculated, Fmi2Initial.approx)
        ]
        # Outputs are sampled at the end of each step: none depends on an input.
        outputs = structure.find("Outputs")
        for unknown in [] if outputs is None else outputs:
            unknown.set("dependencies", "")
        if initial_unknowns:
            index_of = {var.name: index for index, var in enumerate(self.vars.values(), start=1)}
            names = list(self.vars.values())
            node = SubElement(structure, "InitialUnknowns")
            for index in initial_unknowns:
                name = names[index - 1].name
                if name not in self.INITIAL_DEPENDENCIES:
                    raise KeyError(f"{type(self).__name__}.INITIAL_DEPENDENCIES does not declare output {name!r}")
                depends_on = sorted(index_of[known] for known in self.INITIAL_DEPENDENCIES[name])
                SubElement(node, "Unknown", index=str(index), dependencies=" ".join(map(str, depends_on)))
        return root

    # -- refusals and warnings ------------------------------------------
    def _report(self, message: str, status: Fmi2Status, level: int) -> None:
        """Log ``message``, named by model and instance, to the host (FMI ``status``) and to LOGGER (``level``)."""
        text = f"{self.modelName} instance '{self.instance_name}': {message}"
        self.log(text, status)
        LOGGER.log(level, text, stacklevel=2)  # the record names the caller (refuse, report_error, warn)

    def refuse(self, message: str) -> bool:
        """Report why a step is not taken (status fmi2Discard, as ``do_step`` returns); returns ``False``."""
        self._report(message, Fmi2Status.discard, logging.ERROR)
        return False

    def report_error(self, message: str) -> None:
        """Report a refused call (status fmi2Error): pythonfmu returns fmi2OK for it, the FMU's binary fmi2Error."""
        self._report(message, Fmi2Status.error, logging.ERROR)

    def warn(self, message: str) -> None:
        """Report a step taken that the host should know about (status fmi2Warning)."""
        self._report(message, Fmi2Status.warning, logging.WARNING)

    # -- typed access (pythonfmu's raise, which is fmi2Fatal) ------------
    def _reference_problem(self, call: str, vrs, fmi_type: str) -> str | None:
        """Why ``call`` on ``vrs`` cannot be done (the first bad reference), or None."""
        for vr in vrs:
            var = self.vars.get(vr)
            if var is None:
                known = ", ".join(f"{v.value_reference} ({v.name})" for v in self.vars.values())
                return f"{call} refused: unknown value reference {vr}; this FMU's value references are {known}."
            found = _fmi_type(var)
            if found != fmi_type:
                return (f"{call} refused: value reference {vr} is `{var.name}`, a {found} variable, "
                        f"not {fmi_type}; use fmi2{'Set' if call.startswith('fmi2Set') else 'Get'}{found}.")
        return None

    def _setting_problem(self, call: str, vrs) -> str:
        """Why the first of ``vrs`` that may not be set now cannot be (its causality, variability, the state)."""
        settable = self._settable()
        vr = next(vr for vr in vrs if not any(vr in setters for setters in settable.values()))
        var = self.vars[vr]
        named = f"`{var.name}` (value reference {vr})"
        if self._phase is TERMINATED:
            return (f"{call} refused after fmi2Terminate: {named} cannot be set in a terminated instance; "
                    "fmi2Reset starts it again.")
        if var.causality == Fmi2Causality.output:
            return f"{call} refused: {named} is an output, which only the FMU sets; a host reads it with fmi2Get."
        if var.causality == Fmi2Causality.parameter and var.variability == Fmi2Variability.fixed:
            return (f"{call} refused in {self._phase}: {named} is a fixed parameter, settable only before "
                    "fmi2ExitInitializationMode; fmi2Reset starts the instance again to take another value.")
        return f"{call} refused in {self._phase}: {named} ({var.causality.name}, {var.variability.name}) cannot be set."

    def _reject_call(self, problem: str) -> None:
        self._rejected_call = problem
        self.report_error(f"{problem} Nothing was changed; every later step is refused until fmi2Reset.")

    # The checks run in the loop of every get and set (these are called for every
    # communication step); the messages are built only for a refused call.
    def _set_values(self, call: str, fmi_type: str, vrs, values) -> None:
        setters = self._settable()[fmi_type]
        try:
            targets = [setters[vr] for vr in vrs]
        except KeyError:  # a reference of another type, none, or a variable not to be set now
            self._reject_call(self._reference_problem(call, vrs, fmi_type) or self._setting_problem(call, vrs))
            return
        if fmi_type == "String" and None in values:
            missing = next(vr for vr, value in zip(vrs, values) if value is None)
            self._reject_call(f"{call} refused: a NULL string for value reference {missing} "
                              f"(`{self.vars[missing].name}`).")
            return
        for setter, value in zip(targets, values):
            setter(value)

    def _get_values(self, call: str, fmi_type: str, vrs, convert) -> list:
        if self._phase is INITIALIZATION_MODE:
            self._initialize_for_reading()
        getters = self._typed_accessors()[0][fmi_type]
        try:
            if convert is None:
                return [getters[vr]() for vr in vrs]
            return [convert(getters[vr]()) for vr in vrs]
        except KeyError:  # a reference of another type, or none
            self._reject_call(self._reference_problem(call, vrs, fmi_type))
            return [PLACEHOLDERS[fmi_type]] * len(vrs)

    def _typed_accessors(self) -> tuple[dict[str, dict], dict[str, dict]]:
        """FMI type -> {value reference: getter}, and the same for setters (built once; add_variable forgets them)."""
        if self._accessors_by_type is None:
            getters: dict[str, dict] = {name: {} for name in PLACEHOLDERS}
            setters: dict[str, dict] = {name: {} for name in PLACEHOLDERS}
            for vr, var in self.vars.items():
                getters[_fmi_type(var)][vr] = var.getter
                setters[_fmi_type(var)][vr] = var.setter
            self._accessors_by_type = getters, setters
            self._settable_by_phase = {}
        return self._accessors_by_type

    def _settable(self) -> dict[str, dict]:
        """FMI type -> {value reference: setter} of the variables a host may set in the instance's state.

        Parameters and inputs before fmi2ExitInitializationMode, then inputs and tunable
        parameters, nothing after fmi2Terminate; never an output (FMI 2.0.4 section 2.2.7).
        """
        found = self._settable_by_phase.get(self._phase)
        if found is None:
            phase, setters = self._phase, self._typed_accessors()[1]

            def allowed(var) -> bool:
                if phase is TERMINATED or var.causality not in (Fmi2Causality.parameter, Fmi2Causality.input):
                    return False
                return (phase is not STEP_COMPLETE or var.causality == Fmi2Causality.input
                        or var.variability == Fmi2Variability.tunable)

            found = self._settable_by_phase[phase] = {
                fmi_type: {vr: setter for vr, setter in by_reference.items() if allowed(self.vars[vr])}
                for fmi_type, by_reference in setters.items()}
        return found

    def set_real(self, vrs, values):
        self._set_values("fmi2SetReal", "Real", vrs, values)

    def set_integer(self, vrs, values):
        self._set_values("fmi2SetInteger", "Integer", vrs, values)

    def set_boolean(self, vrs, values):
        self._set_values("fmi2SetBoolean", "Boolean", vrs, values)

    def set_string(self, vrs, values):
        self._set_values("fmi2SetString", "String", vrs, values)

    def get_real(self, vrs):
        # (no conversion: pythonfmu's PyFloat_AsDouble takes any number, as the base class relies on)
        return self._get_values("fmi2GetReal", "Real", vrs, None)

    def get_integer(self, vrs):
        return self._get_values("fmi2GetInteger", "Integer", vrs, int)

    def get_boolean(self, vrs):
        return self._get_values("fmi2GetBoolean", "Boolean", vrs, bool)

    def get_string(self, vrs):
        return self._get_values("fmi2GetString", "String", vrs, str)

    # -- FMU state (get/set and serialize; see fmu_state for the format) --
    def _get_fmu_state(self) -> dict:
        try:
            variables = {var.name: _plain(var.getter()) for var in self.vars.values()}
            return {
                "format": fmu_state.STATE_FORMAT, "version": fmu_state.STATE_VERSION, "model": type(self).__name__,
                "variables": variables,
                "internal": {"refusal": self._refusal, "time": self._time, **self.internal_state()},
            }
        except Exception as error:  # noqa: BLE001 -- escaping would be fmi2Fatal
            message = f"could not take the FMU state: {describe(error)}"
            self.report_error(message)
            return {"invalid": message}

    def state_byte_limit(self) -> int:
        """The largest serialized state this instance takes (subclasses with a scene: from its size)."""
        return fmu_state.byte_limit(0)

    def _set_fmu_state(self, state) -> None:
        try:
            if isinstance(state, dict) and "invalid" in state:
                raise fmu_state.InvalidState(state["invalid"])
            if isinstance(state, SerializedState):
                try:
                    state = fmu_state.decode(state.blob, type(self).__name__, self.state_byte_limit())
                except fmu_state.InvalidState as error:
                    raise fmu_state.InvalidState(f"serialized FMU state rejected: {error}") from None
            fmu_state.check_envelope(state, type(self).__name__)
            variables, version = state["variables"], state["version"]
            expected = {var.name: _fmi_type(var) for var in self.vars.values()}
            # a variable added since the state's version keeps the instance's value
            newer = {variable.name for variable in self.declared() if variable.added_in_state_version > version}
            missing = set(expected) - set(variables) - newer
            if missing or set(variables) - set(expected):
                raise fmu_state.InvalidState(f"FMU state variables do not match: missing {sorted(missing)}, "
                                             f"unknown {sorted(set(variables) - set(expected))}")
            checked = {name: fmu_state.check_value(name, variables[name], expected[name])
                       for name in expected if name in variables}
            internal = fmu_state.upgrade(state)
            refusal = internal.pop("refusal", None)
            if refusal is not None and not isinstance(refusal, str):
                raise fmu_state.InvalidState(f"FMU state field 'refusal' must be a string or null, got {refusal!r}")
            if "time" not in internal:
                raise fmu_state.InvalidState("FMU state has no field 'time'")
            time = internal.pop("time")
            if time is not None:
                time = fmu_state.check_value("time", time, "Real")
                # NaN only as an old format's unrecorded point (fmu_state.upgrade)
                if not math.isfinite(time) and not (version < 4 and math.isnan(time)):
                    raise fmu_state.InvalidState(f"FMU state field 'time' must be finite, got {time!r}")
            if self.STATE_FIELD is not None and (internal.get(self.STATE_FIELD) is None) != (time is None):
                raise fmu_state.InvalidState(
                    f"FMU state fields {self.STATE_FIELD!r} and 'time' must both be set (an initialized instance) "
                    f"or both be null, got {self.STATE_FIELD!r} = {internal.get(self.STATE_FIELD)!r:.60} "
                    f"and 'time' = {time!r}")
            self.check_restored_variables(checked)
            restore_internal = self.check_internal_state(internal, version)
        except Exception as error:  # noqa: BLE001 -- escaping would be fmi2Fatal
            where = "" if self._time is None else f" (still at t = {self._time!r} s)"
            self._restore_refused = f"FMU state not restored, the instance is unchanged{where}: {describe(error)}"
            self.report_error(self._restore_refused)
            return
        # Everything is checked: only now is the instance changed.
        for name, value in checked.items():
            setattr(self, name, value)
        self._refusal = refusal
        self._time = time
        self._restore_refused = None
        restore_internal()

    @staticmethod
    def _fmu_state_to_bytes(state) -> bytes:
        try:
            if isinstance(state, SerializedState):  # (deserialized and serialized again, never restored)
                return state.blob
            return fmu_state.encode(state)
        except Exception:  # noqa: BLE001 -- escaping would be fmi2Fatal; the empty blob will not load
            return b""

    @classmethod
    def _fmu_state_from_bytes(cls, blob):
        # Called on the class by pythonfmu: an error cannot be logged here (no instance),
        # so it travels in the returned object and is reported by _set_fmu_state, which
        # leaves the instance unchanged. Nor is there a scene to size the state by, so the
        # blob is parsed there, within what the instance's scene can hold (a 65-million-entry
        # warm start took 77 s and 3.7 GB to parse before it could be refused).
        try:
            return SerializedState(fmu_state.checked_blob(blob))
        except Exception as error:  # noqa: BLE001 -- escaping would be fmi2Fatal
            return {"invalid": f"serialized FMU state rejected: {describe(error)}"}

    def internal_state(self) -> dict:
        """JSON-able copy of what decides the future besides the variables: the declared INTERNAL_STATE."""
        return write_fields(self, self.INTERNAL_STATE)

    def check_restored_variables(self, variables: dict) -> None:
        """Refuse (InvalidState) variables of a state that this instance cannot take (subclasses; default: any)."""

    def check_internal_state(self, internal: dict, version: int = fmu_state.STATE_VERSION):
        """Check ``internal`` (from :meth:`internal_state`, of format ``version``) and return a function applying it.

        Raises :class:`fmu_state.InvalidState` without changing the instance
        when something is wrong; applying also forgets the plan (derived data
        are rebuilt at the next step).
        """
        values = read_fields(self, internal, self.INTERNAL_STATE, version)

        def apply():
            for path, value in values.items():
                owner, _, name = path.rpartition(".")
                setattr(self if not owner else attribute(self, owner), name, value)
            self.invalidate()

        return apply

    # -- lifecycle -----------------------------------------------------
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        if self._phase is not INSTANTIATED:
            self._reject_call(f"fmi2SetupExperiment refused in {self._phase}: it is allowed only before "
                              "fmi2EnterInitializationMode.")
            return
        # (a start at inf or NaN would let a first step start from any point, issue 26)
        for name, value in (("startTime", start_time), ("stopTime", stop_time)):
            if value is not None and not math.isfinite(value):
                self._reject_call(f"fmi2SetupExperiment refused: {name} = {value!r} is not a finite time.")
                return
        self._start_time = float(start_time)

    def enter_initialization_mode(self):
        if self._phase is not INSTANTIATED:
            self._reject_call(f"fmi2EnterInitializationMode refused in {self._phase}: an instance is initialized "
                              "once; fmi2Reset starts it again.")
            return
        self._phase = INITIALIZATION_MODE

    def _settings(self) -> tuple:
        """The values of the parameters and inputs, which an initialization is made from."""
        return tuple((type(value), value) for value in
                     (getattr(self, variable.name) for variable in self.declared()
                      if variable.causality in (Fmi2Causality.parameter, Fmi2Causality.input)))

    def _initialize_for_reading(self) -> None:
        """Initialize from the values set so far, once per change of them: what a get in initialization mode
        reads is then the outputs' initial values, as InitialUnknowns declare them (not their defaults).
        An error is kept for fmi2ExitInitializationMode to report (it may still be mended by a set)."""
        settings = self._settings()
        if self._initialized_with is not None and self._initialized_with[0] == settings:
            return
        try:
            self.initialize()
            error = None
        except Exception as failure:  # noqa: BLE001 -- escaping would be fmi2Fatal
            error = failure
        self._initialized_with = (settings, error)

    def exit_initialization_mode(self):
        if self._phase is not INITIALIZATION_MODE:
            again = "" if self._phase is INSTANTIATED else " (an instance is initialized once; fmi2Reset starts it again)"
            self._reject_call(f"fmi2ExitInitializationMode refused in {self._phase}: it must follow "
                              f"fmi2EnterInitializationMode{again}.")
            return
        self._phase = STEP_COMPLETE
        self._time = self._start_time
        read, self._initialized_with = self._initialized_with, None
        try:
            self._refusal = None
            if self._rejected_call is not None:
                raise ParameterError(f"an earlier call was refused: {self._rejected_call}")
            if read is not None and read[0] == self._settings():  # (initialized for a get, nothing set since)
                if read[1] is not None:
                    raise read[1]
            else:
                self.initialize()
        except Exception as error:  # noqa: BLE001 -- escaping would be fmi2Fatal
            self._refusal = f"initialization refused: {describe(error)}"
            self.report_error(self._refusal)

    def terminate(self):
        if self._phase is not STEP_COMPLETE:
            self._reject_call(f"fmi2Terminate refused in {self._phase}: it is allowed after initialization only.")
            return
        self._phase = TERMINATED

    def _communication_point_problem(self, current_time: float, step_size: float) -> str | None:
        """Why a step from ``current_time`` cannot start here (not initialized, another point), or None."""
        if current_time == self._time:
            return None
        if self._time is None:
            return ("not initialized: call fmi2SetupExperiment, fmi2EnterInitializationMode and "
                    "fmi2ExitInitializationMode before fmi2DoStep (also after fmi2Reset).")
        if math.isnan(self._time) and math.isfinite(current_time):  # restored from a state without it (TIME_NOT_RECORDED)
            return None
        slack = COMMUNICATION_POINT_TOLERANCE * max(abs(self._time), abs(current_time), step_size)
        if math.isfinite(current_time) and abs(current_time - self._time) <= slack:
            return None
        problem = (f"fmi2DoStep from currentCommunicationPoint = {current_time!r} s, but the instance is at "
                   f"t = {self._time!r} s (expected currentCommunicationPoint = {self._time!r}); no step taken.")
        if self._restore_refused is not None:
            problem += f" The last fmi2SetFMUstate was refused: {self._restore_refused}"
        return problem

    def do_step(self, current_time: float, step_size: float) -> bool:
        # The common case first, in one test: at the instance's point, nothing refused, a
        # positive finite step (NaN fails every comparison). Anything else takes the
        # checks below, which say what is wrong.
        if current_time == self._time and self._refusal is None and self._rejected_call is None and (
                self._phase is STEP_COMPLETE and 0.0 < step_size < math.inf):
            try:
                self.advance(current_time, step_size)
                self._time = current_time + step_size
                return True
            except Exception as error:  # noqa: BLE001 -- escaping would be fmi2Fatal
                return self._refuse_step(current_time, step_size, error)
        return self._checked_step(current_time, step_size)

    def _checked_step(self, current_time: float, step_size: float) -> bool:
        try:
            if self._phase is TERMINATED:
                return self.refuse(f"fmi2DoStep refused after fmi2Terminate: a terminated instance takes no step "
                                   f"(t = {current_time:g} s); fmi2Reset starts it again.")
            if self._phase is not STEP_COMPLETE:
                return self.refuse(f"fmi2DoStep refused in {self._phase}: not initialized: call "
                                   "fmi2SetupExperiment, fmi2EnterInitializationMode and fmi2ExitInitializationMode "
                                   "before fmi2DoStep (also after fmi2Reset).")
            if self._rejected_call is not None:
                return self.refuse(f"an earlier call was refused: {self._rejected_call} "
                                   f"(no step taken at t = {current_time:g} s; fmi2Reset clears it)")
            if self._refusal is not None:
                return self.refuse(f"{self._refusal} (no step taken at t = {current_time:g} s)")
            if not (math.isfinite(step_size) and step_size > 0):
                return self.refuse(
                    f"the communication step size must be > 0 and finite but was {step_size!r} "
                    f"(at t = {current_time:g} s); no step taken."
                )
            problem = self._communication_point_problem(current_time, step_size)
            if problem is not None:
                return self.refuse(problem)
            self.advance(current_time, step_size)
            # the host's own points from here on: its round-off does not accumulate against ours
            self._time = current_time + step_size
            return True
        except Exception as error:  # noqa: BLE001 -- escaping would be fmi2Fatal
            return self._refuse_step(current_time, step_size, error)

    def _refuse_step(self, current_time: float, step_size: float, error: Exception) -> bool:
        return self.refuse(f"step from t = {current_time:g} s by {step_size:g} s refused, state kept at "
                           f"t = {current_time:g} s: {describe(error)}")

    def initialize(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def advance(self, current_time: float, step_size: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


class SerializedState(NamedTuple):
    """A deserialized FMU state not parsed yet (see ``SafeSlave._fmu_state_from_bytes``)."""

    blob: bytes


def _fmi_type(var) -> str:
    for cls in (Real, Integer, Boolean, String):
        if isinstance(var, cls):
            return cls.__name__
    raise TypeError(f"unsupported variable type {type(var).__name__}")


def _plain(value):
    """A JSON-able, non-aliasing copy of a variable's value."""
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    return value.item()  # a numpy scalar


def describe(error: Exception) -> str:
    """The message of an expected error, or its type and message for an unexpected one."""
    if isinstance(error, (ParameterError, StepFailure, SceneError, fmu_state.InvalidState)):
        return str(error)
    if isinstance(error, ModuleNotFoundError) and error.name:  # (numba is imported at the first compiled step)
        package = error.name.partition(".")[0]
        return (f"the host's Python ({sys.executable}) lacks the package {package!r} that this step needs: the FMU "
                f"runs in the host's own Python, which needs stiffspring's dependencies; install it there with "
                f"{sys.executable} -m pip install {package}")
    if isinstance(error, MemoryError):  # (the estimate let the scene through, the machine did not)
        return ("out of memory: the scene or its solve needed more memory than the process could get; use a smaller "
                "scene, or a `max_memory` below this machine's free memory so that such scenes are refused up front")
    return f"internal error {type(error).__name__}: {error}"


__all__ = [
    "Fmi2Causality", "Fmi2Variability", "Fmi2Initial", "ParameterError", "SafeSlave", "require_real", "LOGGER",
]

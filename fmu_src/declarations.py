"""Each FMU variable and each internal-state field, declared once.

A slave class lists its variables as class attributes::

    class ParticleOnLine(SafeSlave):
        k = Parameter("Real", TUNABLE, 1000.0, "penalty stiffness", unit="N/m", check=real(minimum=0.0))
        fx = Input("Real", 0.0, "dragging force, x component", unit="N")
        x = Output("Real", CONTINUOUS, "particle x position", unit="m")

and everything else follows from that one declaration: :class:`SafeSlave`
registers them with pythonfmu in declaration order, with their units, and
sets the defaults; the FMU state lists and checks them by type; the docs'
variable tables are rendered from them (:func:`variable_table`, checked
against the pages by the tests); the tests read their expectations from
them.

Parameters are data descriptors: setting one (from the host, a restored FMU
state or a test) forgets the instance's step plan, the one place where data
derived from the parameters is invalidated (:meth:`SafeSlave.invalidate`).
Inputs and outputs are plain instance attributes, because they are set and
read on every communication step and a descriptor would cost each access a
Python call.

The internal state (what decides the future besides the variables) is
declared the same way, as :class:`StateField` entries naming the
attribute that holds each field and its :class:`FieldType`, which writes
the JSON value and reads it back checked.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Variability, Integer, Real, String

from integrator import METHODS, SecondOrderState, StepProposal
from integrator.linalg.factorizations import SolveMemory

from .fmu_state import InvalidState, check_proposal, check_value, float_list, proposal_fields

FMI_TYPES = {"Real": Real, "Integer": Integer, "String": String}
FIXED, TUNABLE = Fmi2Variability.fixed, Fmi2Variability.tunable
CONTINUOUS, DISCRETE = Fmi2Variability.continuous, Fmi2Variability.discrete


class ParameterError(ValueError):
    """A variable holds a value the model cannot run with."""


# -- checkers: a variable's value as the model uses it, or ParameterError -----------

class Checker:
    """Checks one variable's value; ``check(variable, value)`` returns the value as the model uses it."""

    def __call__(self, variable: "Variable", value):  # pragma: no cover - abstract
        raise NotImplementedError


class real(Checker):
    """A finite number, optionally at least (``strict``: above) ``minimum``."""

    def __init__(self, minimum: float | None = None, *, strict: bool = False):
        self.minimum, self.strict = minimum, strict

    def __call__(self, variable, value) -> float:
        return require_real(variable.name, value, minimum=self.minimum, strict=self.strict, what=variable.what)


class one_of(Checker):
    """One of the listed values (names of methods, paths, orders)."""

    def __init__(self, choices, *, what: str = "value"):
        self.choices, self.kind = tuple(choices), what

    def __call__(self, variable, value):
        if type(value) is bool or value not in self.choices:
            raise ParameterError(f"`{variable.name}` = {value!r:.80} is not a known {self.kind}; "
                                 f"valid {self.kind}s: {', '.join(map(str, self.choices))}.")
        return value


def require_real(name: str, value, *, minimum: float | None = None, strict: bool = False, what: str = "") -> float:
    """Return ``value`` as a float, or raise :class:`ParameterError` naming ``name`` and the value."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"`{name}` must be a number, got {value!r:.80}{what}.") from None
    if not math.isfinite(number):
        raise ParameterError(f"`{name}` must be finite, got {number!r:.80}{what}.")
    if minimum is not None and (number < minimum or (strict and number == minimum)):
        relation = ">" if strict else ">="
        raise ParameterError(f"`{name}` must be {relation} {minimum:g}, got {number!r:.80}{what}.")
    return number


# -- variables ------------------------------------------------------------------

#: The largest fmi2Integer (32-bit): a count past it would wrap, or leave an OverflowError set in pythonfmu
FMI2_INTEGER_MAX = 2**31 - 1


def count_output(count: int) -> int:
    """A count (substeps, iterations) as an Integer output: saturated at :data:`FMI2_INTEGER_MAX`.

    The closed form takes any number of substeps in one evaluation, so 1e10
    substeps of 1e-10 s are a valid step; the output then reads 2147483647.
    """
    return count if count <= FMI2_INTEGER_MAX else FMI2_INTEGER_MAX


class Variable:
    """One FMU variable: its FMI type, causality, variability, default, unit, description and checker."""

    causality: Fmi2Causality

    def __init__(self, fmi_type: str, variability: Fmi2Variability, default, description: str, *,
                 unit: str | None = None, check: Callable | None = None, added_in_state_version: int = 2,
                 label: str | None = None):
        """``label``: what the value is, in a refusal's message (default: the description up to its first ``;``)."""
        if fmi_type not in FMI_TYPES:
            raise TypeError(f"unsupported FMI type {fmi_type!r}")
        self.fmi_type, self.variability, self.default = fmi_type, variability, default
        self.description, self.unit = description, unit
        self.label = label if label is not None else description.split(";")[0]
        self.checker = check if check is not None else (real() if fmi_type == "Real" else None)
        #: FMU states of an older format version may lack the variable (it keeps its value).
        self.added_in_state_version = added_in_state_version
        self.name = ""

    def __set_name__(self, owner, name):
        self.name = name

    @property
    def what(self) -> str:
        """What the value is, for messages: `` (label, unit)``."""
        return f" ({self.label}, {self.unit})" if self.unit not in (None, "1") else f" ({self.label})"

    def check(self, value):
        """``value`` as the model uses it; raises ParameterError naming the variable and the value."""
        return value if self.checker is None else self.checker(self, value)

    def pythonfmu_variable(self, **accessors):
        return FMI_TYPES[self.fmi_type](self.name, causality=self.causality, variability=self.variability,
                                        description=self.description, **accessors)


_UNSET = object()


class Parameter(Variable):
    """A parameter; setting it forgets the instance's step plan (see the module docstring)."""

    causality = Fmi2Causality.parameter

    def __get__(self, instance, owner=None):
        if instance is None:
            return self
        return instance.__dict__[self.name]

    def __set__(self, instance, value):
        state = instance.__dict__
        old = state.get(self.name, _UNSET)
        state[self.name] = value
        # A host may send every tunable parameter before each step: an equal value keeps the plan
        # (NaN is never equal, and 1 is not 1.0 here: the check may see them differently).
        if type(old) is not type(value) or old != value:
            instance.invalidate()


class Input(Variable):
    causality = Fmi2Causality.input

    def __init__(self, fmi_type: str, default, description: str, **kwargs):
        super().__init__(fmi_type, CONTINUOUS, default, description, **kwargs)


class Output(Variable):
    causality = Fmi2Causality.output

    def __init__(self, fmi_type: str, variability: Fmi2Variability, description: str, **kwargs):
        default = {"Real": 0.0, "Integer": 0, "String": ""}[fmi_type]
        super().__init__(fmi_type, variability, kwargs.pop("default", default), description, **kwargs)


class ObservedOutput(Output):
    """An output computed from the state only when a host reads it (an energy is a pass over every spring,
    which a host that reads only the handle should not pay for at every step).

    The instance forgets the value when it publishes a new state (removes it from its
    ``__dict__``); the next read finds this descriptor, and ``instance.observe()`` sets every
    observed output from the state published last. A value once read stays until then.
    """

    def __get__(self, instance, owner=None):
        if instance is None:
            return self
        instance.observe()
        return instance.__dict__[self.name]


def declared_variables(cls) -> tuple[Variable, ...]:
    """The variables a slave class declares, base classes' first, each in declaration order.

    A subclass attribute of a base's variable's name that is not a variable hides it (an FMU
    exported per scene has no `scene` parameter: its scene is in its resources).
    """
    found: dict[str, Variable] = {}
    for klass in reversed(cls.__mro__):
        for name, value in vars(klass).items():
            if isinstance(value, Variable):
                found[name] = value
            elif name in found:
                del found[name]
    return tuple(found.values())


def variable_table(cls) -> str:
    """The docs' Markdown table of ``cls``'s variables (docs/fmus.md, scenes.md, pipelines.md hold them)."""
    rows = ["| name | causality / variability | meaning |", "| --- | --- | --- |"]
    for variable in declared_variables(cls):
        kind = variable.causality.name
        if variable.fmi_type != "Real":
            kind = f"{variable.fmi_type} {kind}"
        if variable.causality == Fmi2Causality.parameter:
            kind += f", {variable.variability.name}"
        parts = [variable.description]
        if variable.unit not in (None, "1"):
            parts.append(variable.unit)
        if variable.causality != Fmi2Causality.output:
            parts.append(f"default {_format_default(variable.default)}")
        meaning = "; ".join(parts)
        rows.append(f"| `{variable.name}` | {kind} | {meaning.replace('|', chr(92) + '|')} |")
    return "\n".join(rows)


def _format_default(value) -> str:
    if value == "":
        return "empty"  # (two backticks with nothing between render as nothing)
    if isinstance(value, str):
        return f"`{value}`"
    if isinstance(value, float):
        return f"{value:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")
    return str(value)


# -- internal state -------------------------------------------------------------

class FieldType(NamedTuple):
    """How one internal-state field is written to JSON and read back checked.

    ``read(name, value, fields, instance)`` gets the fields read before it
    (by name) and the instance, for a field whose shape depends on another
    (the particle's state on its order) or on the instance (a scene's size);
    it raises InvalidState naming the field.
    """

    write: Callable
    read: Callable


class StateField(NamedTuple):
    """An internal-state field: its name in the FMU state, the instance attribute holding it, its type.

    A field added in a later format version has ``added_in_state_version``; a state
    of an older version, which lacks it, reads ``missing`` (a JSON value) in its place.
    """

    name: str
    attribute: str
    type: FieldType
    added_in_state_version: int = 2
    missing: object = None


def nullable(field_type: FieldType) -> FieldType:
    return FieldType(lambda value: None if value is None else field_type.write(value),
                     lambda name, value, fields, instance: None if value is None else field_type.read(name, value, fields, instance))


REAL_FIELD = FieldType(lambda value: value, lambda name, value, fields, instance: check_value(name, value, "Real"))


def _read_time(name, value, fields, instance) -> float:
    time = check_value(name, value, "Real")
    if not math.isfinite(time):  # (issue 26: a start time of -inf was taken, and the paths' phase with it)
        raise InvalidState(f"FMU state field {name!r} must be a finite time, got {time!r}")
    return time


#: A time in seconds: a finite Real.
TIME_FIELD = FieldType(lambda value: value, _read_time)


def integer_field(*choices: int) -> FieldType:
    def read(name, value, fields, instance):
        number = check_value(name, value, "Integer")
        if number not in choices:
            raise InvalidState(f"FMU state field {name!r} must be one of {', '.join(map(str, choices))}, got {number!r:.80}")
        return number
    return FieldType(lambda value: value, read)


PROPOSAL_FIELD = FieldType(proposal_fields, lambda name, value, fields, instance: StepProposal(*check_proposal(value)))


def _write_interval_history(history: set) -> list:
    """The interval keys as JSON lists, sorted (the state's bytes must not depend on the set's order)."""
    return sorted([identity if isinstance(identity, str) else list(identity), kind, step, substeps,
                   [list(setting) for setting in settings]]
                  for identity, kind, step, substeps, settings in history)


def _read_interval_history(name, value, fields, instance):
    """The intervals stepped before (integrator.stepping.plan.interval_key): [method, kind, step, substeps, settings].

    ``method`` is a method's identity: its name (every method the FMU runs has its default configuration).
    """
    def valid(entry):
        return (isinstance(entry, list) and len(entry) == 5 and entry[0] in METHODS and isinstance(entry[1], str)
                and type(entry[2]) is float and math.isfinite(entry[2]) and type(entry[3]) is int
                and isinstance(entry[4], list) and all(
                    isinstance(setting, list) and len(setting) == 2 and isinstance(setting[0], str)
                    and (setting[1] is None or type(setting[1]) in (bool, int, float, str)) for setting in entry[4]))
    if not (isinstance(value, list) and all(map(valid, value))):
        raise InvalidState(f"FMU state field {name!r} must be a list of [method, kind, step, substeps, settings], "
                           f"got {value!r:.200}")
    return {(identity, kind, step, substeps, tuple(tuple(setting) for setting in settings))
            for identity, kind, step, substeps, settings in value}


#: The intervals a MassSpring system was stepped over before, which decide when the matrix power starts.
LTI_HISTORY_FIELD = FieldType(_write_interval_history, _read_interval_history)


def vector_field(most: Callable) -> FieldType:
    """A vector of at most ``most(instance)`` numbers (CG's warm start: a solution on the scene's free dofs)."""
    def read(name, value, fields, instance):
        if not isinstance(value, list):
            raise InvalidState(f"FMU state field {name!r} must be a list of numbers or null, got {type(value).__name__}")
        if len(value) > most(instance):
            raise InvalidState(f"FMU state field {name!r} holds {len(value)} numbers, more than the "
                               f"{most(instance)} degrees of freedom of the instance's scene")
        return np.array(float_list(name, value, len(value)))
    return FieldType(lambda value: value.tolist(), read)


def solve_memory_field(size: Callable) -> FieldType:
    """CG's last solutions, ``{"taus": [...], "solutions": [[...], ...]}`` (one or two, each of ``size(instance)``
    numbers, the newest last), as an :class:`integrator.linalg.factorizations.SolveMemory`."""
    def read(name, value, fields, instance):
        if not isinstance(value, dict) or set(value) != {"taus", "solutions"}:
            raise InvalidState(f"FMU state field {name!r} must be null or an object with taus and solutions, "
                               f"got {value!r:.80}")
        taus, solutions = value["taus"], value["solutions"]
        if not (isinstance(taus, list) and isinstance(solutions, list) and 1 <= len(taus) == len(solutions) <= 2):
            raise InvalidState(f"FMU state field {name!r} must hold one or two taus and as many solutions, got "
                               f"{value!r:.80}")
        length = size(instance)
        return SolveMemory(tuple(check_value(f"{name}.taus[{i}]", tau, "Real") for i, tau in enumerate(taus)),
                           tuple(np.array(float_list(f"{name}.solutions[{i}]", solution, length))
                                 for i, solution in enumerate(solutions)))
    return FieldType(lambda memory: {"taus": list(memory.taus), "solutions": [x.tolist() for x in memory.solutions]},
                     read)


def tuple_field(length: int) -> FieldType:
    """A tuple of ``length`` JSON scalars (a memory key, such as the stability warning's parameters)."""
    def read(name, value, fields, instance):
        if not (isinstance(value, list) and len(value) == length
                and all(isinstance(item, (str, int, float)) for item in value)):
            raise InvalidState(f"FMU state field {name!r} must be null or a list of {length} values, got {value!r:.80}")
        return tuple(value)
    return FieldType(list, read)


def second_order_state_field(size: Callable) -> FieldType:
    """``{"x": [...], "v": [...]}`` of ``size(instance)`` numbers each, as a SecondOrderState."""
    def read(name, value, fields, instance):
        if not isinstance(value, dict) or set(value) != {"x", "v"}:
            raise InvalidState(f"FMU state field {name!r} must be an object with x and v, got {value!r:.80}")
        length = size(instance)
        return SecondOrderState(np.array(float_list("x", value["x"], length)),
                                np.array(float_list("v", value["v"], length)))
    return FieldType(lambda state: {"x": state.x.tolist(), "v": state.v.tolist()}, read)


def attribute(instance, path: str):
    """``instance.a.b`` for the path ``"a.b"`` (a field may live on a part of the instance, such as its solver)."""
    for name in path.split("."):
        instance = getattr(instance, name)
    return instance


def write_fields(instance, fields: tuple[StateField, ...]) -> dict:
    return {field.name: field.type.write(attribute(instance, field.attribute)) for field in fields}


def read_fields(instance, internal: dict, fields: tuple[StateField, ...], version: int) -> dict:
    """Attribute -> checked value for every declared field of ``internal`` (of format ``version``); raises InvalidState."""
    internal = {**{field.name: field.missing for field in fields if field.added_in_state_version > version},
                **internal}
    names = [field.name for field in fields]
    if set(internal) != set(names):
        raise InvalidState(f"{type(instance).__name__} internal state fields must be {', '.join(names)}; got {sorted(internal)}")
    read: dict = {}
    for field in fields:
        read[field.name] = field.type.read(field.name, internal[field.name], read, instance)
    return {field.attribute: read[field.name] for field in fields}

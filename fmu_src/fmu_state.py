"""FMU state snapshots and their serialized form.

In memory a snapshot is a plain dict (lists, not arrays: pythonfmu keeps the
state object by reference, so nothing in it may alias the live instance).
Serialized, it is UTF-8 JSON in this documented, versioned format::

    {
      "format": "stiffspring-fmu-state",
      "version": 7,
      "model": "ParticleOnLine",
      "variables": {"k": 1000.0, "method": "implicit_euler", "order": 1, ...},
      "internal": {"refusal": null, "time": 0.5, ...}   # the communication point, then model-specific fields
    }

Every registered variable appears under ``variables`` with its FMI type's
JSON type (Real: number, Integer: integer, Boolean: true/false, String:
string); non-finite Reals are written as the JSON extensions ``NaN``,
``Infinity`` and ``-Infinity`` (as Python's json module does). Floats are
written with ``repr``, which round-trips exactly, so a restored instance
continues bit for bit.

Loading parses JSON only (never pickle) and checks the envelope, then every
field's name and type, before anything of the instance is changed; a blob
that fails any check is reported and ignored.
"""

from __future__ import annotations

import json

STATE_FORMAT = "stiffspring-fmu-state"
#: 2: the adaptive step hint and the `tolerance` parameter; 3: the hint became the
#: controller's whole proposal (step, order, error), for the PI and extrapolation controllers;
#: 4: the instance's communication point `time` (a restore moves the instance there);
#: 5: MassSpring's planner history `lti_history` (which intervals it has seen once);
#: 6: MassSpring's output `solver_path_code` (derived from `solver_path` when restoring an older state);
#: 7: MassSpring's parameter `record` (a restore keeps the instance's own, see fmu_src.recording);
#: 8: MassSpring's CG memory `solve_memory` (the last solutions, which the next step's first solves start from).
STATE_VERSION = 8
#: Older versions this FMU still loads, upgraded by :func:`upgrade` (variables added
#: since keep the instance's values; see ``added_in_state_version`` in fmu_src.declarations).
READABLE_VERSIONS = (2, 3, 4, 5, 6, 7, 8)
#: The communication point of a state written before version 4 recorded it: the
#: restored instance takes the host's next point as its own.
TIME_NOT_RECORDED = float("nan")
#: A blob larger than this is refused before parsing (a ParticleOnLine state is
#: under 1 kB; a MassSpring cloth of 10^5 particles about 15 MB).
MAX_STATE_BYTES = 1 << 28


class InvalidState(ValueError):
    """A serialized or in-memory FMU state that cannot be restored."""


def encode(state: dict) -> bytes:
    return json.dumps(state, separators=(",", ":")).encode("utf-8")


#: What a state may take besides its scene's numbers (variables, proposal, planner history), bytes.
STATE_BYTES_BESIDES_THE_SCENE = 1 << 20
#: Bytes per number of a scene's dofs a state may take: positions, velocities, CG's warm
#: start and its two last solutions, each number at most 24 characters and a comma, with room to spare.
STATE_BYTES_PER_DOF = 5 * 32


def byte_limit(dofs: int) -> int:
    """The largest serialized state an instance of ``dofs`` degrees of freedom takes (at most :data:`MAX_STATE_BYTES`)."""
    return min(MAX_STATE_BYTES, STATE_BYTES_BESIDES_THE_SCENE + STATE_BYTES_PER_DOF * dofs)


def checked_blob(blob) -> bytes:
    """``blob`` as bytes, refused (InvalidState) when it is not bytes or larger than any state."""
    if not isinstance(blob, (bytes, bytearray)):
        raise InvalidState(f"serialized state must be bytes, got {type(blob).__name__}")
    if len(blob) > MAX_STATE_BYTES:
        raise InvalidState(f"serialized state of {len(blob)} bytes exceeds the limit of {MAX_STATE_BYTES}")
    return bytes(blob)


def decode(blob: bytes, model: str, max_bytes: int = MAX_STATE_BYTES) -> dict:
    """Parse and check the envelope of a serialized state of at most ``max_bytes``; raises InvalidState."""
    blob = checked_blob(blob)
    if len(blob) > max_bytes:
        raise InvalidState(f"serialized state of {len(blob)} bytes is larger than a state of this instance's scene "
                           f"can be ({max_bytes} bytes): it holds more numbers than the scene has")
    try:
        state = json.loads(bytes(blob).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as error:
        raise InvalidState(f"serialized state is not valid UTF-8 JSON (truncated or corrupted?): {error}") from None
    except RecursionError:  # the parser recurses once per level; the format needs 4
        raise InvalidState("serialized state nests lists or objects too deeply (the format needs 4 levels)") from None
    check_envelope(state, model)
    return state


def check_envelope(state, model: str) -> None:
    if not isinstance(state, dict):
        raise InvalidState(f"FMU state must be a JSON object, got {type(state).__name__}")
    if state.get("format") != STATE_FORMAT:
        raise InvalidState(f"not a stiffspring FMU state (format {state.get('format')!r:.80}, expected {STATE_FORMAT!r})")
    version = state.get("version")
    if type(version) is not int or version not in READABLE_VERSIONS:
        readable = ", ".join(map(str, READABLE_VERSIONS))
        raise InvalidState(f"unsupported FMU state version {version!r:.80} (this FMU reads versions {readable})")
    if state.get("model") != model:
        raise InvalidState(f"FMU state of model {state.get('model')!r:.80} cannot be loaded into {model!r}")
    for key in ("variables", "internal"):
        if not isinstance(state.get(key), dict):
            raise InvalidState(f"FMU state field {key!r} must be an object")


def upgrade(state: dict) -> dict:
    """The ``internal`` fields of an envelope-checked ``state`` in the current version's form (a new dict).

    Version 2 kept the adaptive step alone (``step_hint``): it becomes the
    proposal's step, with no order and no error memory. Versions 2 and 3 did
    not record the communication point: :data:`TIME_NOT_RECORDED`.
    """
    internal = dict(state["internal"])
    version = state["version"]
    if version == 2 and isinstance(internal, dict) and "step_hint" in internal:
        internal["proposal"] = {"step": internal.pop("step_hint"), "order": 0, "error": 0.0}
    if version < 4:
        internal.setdefault("time", TIME_NOT_RECORDED)
    return internal


def check_value(name: str, value, fmi_type: str):
    """Return ``value`` checked against its FMI type; raises InvalidState."""
    if fmi_type == "Real":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InvalidState(f"FMU state variable {name!r} must be a number, got {value!r:.80}")
        try:
            return float(value)
        except OverflowError:  # an integer of hundreds of digits
            raise InvalidState(f"FMU state variable {name!r} must be a number a Real can hold, got an integer of "
                               f"{len(str(abs(value)))} digits") from None
    if fmi_type == "Integer":
        if isinstance(value, bool) or not isinstance(value, int) or not -2**31 <= value < 2**31:
            raise InvalidState(f"FMU state variable {name!r} must be a 32-bit integer, got {value!r:.80}")
        return value
    if fmi_type == "Boolean":
        if not isinstance(value, bool):
            raise InvalidState(f"FMU state variable {name!r} must be true or false, got {value!r:.80}")
        return value
    if not isinstance(value, str):
        raise InvalidState(f"FMU state variable {name!r} must be a string, got {value!r:.80}")
    return value


def float_list(name: str, value, length: int) -> list[float]:
    """A list of ``length`` numbers (finite or not), checked; raises InvalidState."""
    if not isinstance(value, list) or len(value) != length:
        raise InvalidState(f"FMU state field {name!r} must be a list of {length} numbers, got {value!r:.80}")
    return [check_value(f"{name}[{i}]", item, "Real") for i, item in enumerate(value)]


def proposal_fields(proposal) -> dict:
    """The adaptive controller's proposal (:class:`integrator.StepProposal`) as JSON fields."""
    return {"step": proposal.step, "order": proposal.order, "error": proposal.error}


def check_proposal(value) -> tuple[float, int, float]:
    """``(step, order, error)`` of a serialized proposal, checked; raises InvalidState.

    ``step``: the next step, s, finite and >= 0 (0: none yet); ``order``: the next
    order, 0..32 (0: a single-order method); ``error``: the last accepted scaled
    error, finite and >= 0.
    """
    if not isinstance(value, dict) or set(value) != {"step", "order", "error"}:
        raise InvalidState(f"FMU state field 'proposal' must be an object with step, order, error; got {value!r:.80}")
    step = check_value("proposal.step", value["step"], "Real")
    order = check_value("proposal.order", value["order"], "Integer")
    error = check_value("proposal.error", value["error"], "Real")
    for name, number in (("step", step), ("error", error)):
        if not (number >= 0 and number < float("inf")):
            raise InvalidState(f"FMU state field 'proposal.{name}' must be a finite number >= 0, got {number!r:.80}")
    if not 0 <= order <= 32:
        raise InvalidState(f"FMU state field 'proposal.order' must be 0..32, got {order!r:.80}")
    return step, order, error

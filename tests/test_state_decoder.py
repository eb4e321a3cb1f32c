"""Every field of every FMU's state, replaced by any JSON value, is restored or refused by name: never an
"internal error", and a refused state leaves the instance as it was (issue 26: "every decoder refuses by
field"; a property test over the fields of the five FMUs' states)."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmu_src.crane_tip import CraneTip
from fmu_src.drag_controller import DragController
from fmu_src.mass_spring import MassSpring
from fmu_src.particle_on_line import ParticleOnLine
from fmu_src.scene_fmu import scene_slave
from tests.conftest import TETHER_SCENE
from tests.helpers import initialized

SLAVES = {
    "ParticleOnLine": lambda: initialized(ParticleOnLine, order=2, y0=0.3),
    "DragController": lambda: initialized(DragController),
    "MassSpring": lambda: initialized(MassSpring, scene="chain:5", h=1e-3, method="rosenbrock"),
    "CraneTip": lambda: initialized(CraneTip),
    "Tether": lambda: initialized(scene_slave("Tether", TETHER_SCENE), h=1e-3),
}


def stepped(name: str):
    slave = SLAVES[name]()
    assert slave.do_step(0.0, 0.01)
    return slave


def paths(value, prefix=()):
    """Every place in a JSON value: each object key, a list's first and last element, and the value itself."""
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from paths(item, (*prefix, key))
    elif isinstance(value, list) and value:
        for index in sorted({0, len(value) - 1}):
            yield from paths(value[index], (*prefix, index))


def replaced(value, path, new):
    if not path:
        return new
    copy = list(value) if isinstance(value, list) else dict(value)
    copy[path[0]] = replaced(value[path[0]], path[1:], new)
    return copy


def nested(depth: int, leaf=0.0):
    value = leaf
    for _ in range(depth):
        value = [value]
    return value


#: What a field may be replaced by: every JSON kind, and the shapes that broke decoders before (deep
#: nesting, huge integers, long strings and lists, non-finite numbers).
JSON_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70), st.just(10**400),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20), st.just("x" * 100_000),
    st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=8), st.just([0.0] * 200_000),
    st.builds(nested, st.integers(min_value=1, max_value=900)),  # (deeper: json.dumps itself recurses too far)
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)


@pytest.mark.parametrize("name", SLAVES)
def test_a_state_with_any_field_replaced_is_restored_or_refused_by_name(name):
    source = stepped(name)
    blob = source._fmu_state_to_bytes(source._get_fmu_state())
    state = json.loads(blob)
    places = [path for path in paths(state) if path]
    target = stepped(name)
    before = target._fmu_state_to_bytes(target._get_fmu_state())

    @settings(max_examples=120, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
    @given(st.sampled_from(places), JSON_VALUES)
    def check(path, value):
        edited = json.dumps(replaced(state, path, value), allow_nan=True).encode()
        target.log_queue.clear()
        target._set_fmu_state(target._fmu_state_from_bytes(edited))
        messages = [message.msg for message in target.log_queue]
        assert not [m for m in messages if "internal error" in m], (path, messages)
        if target._restore_refused is not None:
            assert target._fmu_state_to_bytes(target._get_fmu_state()) == before, path
        else:  # (a value the field takes: put the instance back)
            target._set_fmu_state(target._fmu_state_from_bytes(before))
            assert target._restore_refused is None

    check()


def test_the_paths_reach_every_internal_field():
    state = json.loads(stepped("MassSpring")._fmu_state_to_bytes(stepped("MassSpring")._get_fmu_state()))
    reached = {path[1] for path in paths(state) if len(path) > 1 and path[0] == "internal"}
    assert reached == set(state["internal"]) and math.isfinite(len(reached))

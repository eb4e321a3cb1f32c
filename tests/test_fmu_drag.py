"""DragController through fmpy: description, cursor paths, the spring-damper force, refusals."""

from __future__ import annotations

import math

import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from tests.fmu_driver import Driven


def test_fmpy_validate_finds_no_problem(drag_fmu):
    assert validate_fmu(str(drag_fmu)) == []


def test_every_variable_has_a_description_and_every_real_a_unit(drag_fmu):
    variables = read_model_description(str(drag_fmu)).modelVariables
    assert all(v.description for v in variables) and all(v.unit for v in variables if v.type == "Real")


@pytest.mark.parametrize("path, expected", [
    ("point", lambda t: (1.0, 0.5)),
    ("line", lambda t: (1.0 + 0.5 * t * math.cos(0.3), 0.5 + 0.5 * t * math.sin(0.3))),
    ("circle", lambda t: (1.0 + 0.5 * math.cos(t), 0.5 + 0.5 * math.sin(t))),  # speed / radius = 1 rad/s
])
def test_cursor_follows_its_path(drag_fmu, path, expected):
    result = simulate_fmu(str(drag_fmu), stop_time=2.0, output_interval=0.25,
                          start_values=dict(path=path, direction=0.3, speed=0.5, radius=0.5))
    for t, cx, cy in zip(result["time"], result["cursor_x"], result["cursor_y"]):
        assert (cx, cy) == (pytest.approx(expected(t)[0], abs=1e-14), pytest.approx(expected(t)[1], abs=1e-14))


def test_force_is_the_spring_damper_on_the_particle_state(drag_unzipped):
    fmu = Driven(drag_unzipped, start_values=dict(kc=40.0, cc=3.0, target_x=2.0, target_y=-1.0))
    try:
        for name, value in dict(x=0.5, y=0.25, vx=1.5, vy=-2.0).items():
            fmu.set(name, value)
        assert fmu.step(0.1)
        assert (fmu.get("fx"), fmu.get("fy")) == (40.0 * 1.5 - 3.0 * 1.5, 40.0 * -1.25 - 3.0 * -2.0)
    finally:
        fmu.close()


REFUSALS = [
    (dict(kc=-1.0), ["`kc`", "-1.0"]),
    (dict(cc=math.nan), ["`cc`", "nan"]),
    (dict(path="spiral"), ["`path`", "'spiral'", "point, line, circle"]),
    (dict(path="circle", radius=0.0), ["`radius`", "0.0"]),
    (dict(speed=math.inf), ["`speed`", "inf"]),
    (dict(x=math.nan), ["`x`", "nan"]),
]


@pytest.mark.parametrize("start_values, expected", REFUSALS, ids=[str(s) for s, _ in REFUSALS])
def test_bad_value_is_refused_without_fatal(drag_unzipped, start_values, expected):
    fmu = Driven(drag_unzipped, start_values=start_values)
    try:
        assert not fmu.step(0.1)
        assert fmu.last_status == 2  # fmi2Discard
        assert all(text in fmu.refusals[-1] for text in expected), fmu.refusals
    finally:
        fmu.close()


def test_serialized_state_restores_the_start_time(drag_unzipped):
    source = Driven(drag_unzipped, instance_name="source", start_values=dict(path="circle"), start_time=1.0)
    target = Driven(drag_unzipped, instance_name="target", start_values=dict(path="circle"))
    try:
        source.step(0.5)
        target.restore_serialized(source.serialized_state(), source.time)
        assert source.run([0.25, 0.25]) == target.run([0.25, 0.25])
    finally:
        source.close()
        target.close()

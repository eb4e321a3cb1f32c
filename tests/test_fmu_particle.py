"""ParticleOnLine through fmpy: the model description, the slides' numbers, agreement with the
library, tunable parameters, communication steps, and every refused input."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

import integrator as lib
from tests.fmu_driver import Driven
from tests.helpers import fitted_order

FMI_DISCARD = 2

def run(fmu, *, stop_time=1.0, interval=0.1, **start_values):
    return simulate_fmu(str(fmu), stop_time=stop_time, output_interval=interval, start_values=start_values)


# -- model description ---------------------------------------------------
def test_fmpy_validate_finds_no_problem(particle_fmu):
    assert validate_fmu(str(particle_fmu)) == []


def test_every_variable_has_a_description_and_every_real_a_unit(particle_fmu):
    description = read_model_description(str(particle_fmu))
    assert all(v.description for v in description.modelVariables)
    assert all(v.unit for v in description.modelVariables if v.type == "Real")


def test_fmu_declares_variable_communication_steps(particle_fmu):
    assert read_model_description(str(particle_fmu)).coSimulation.canHandleVariableCommunicationStepSize


def test_defaults_are_the_documented_ones(particle_fmu):
    starts = {v.name: v.start for v in read_model_description(str(particle_fmu)).modelVariables}
    assert (float(starts["k"]), float(starts["h"]), starts["method"], int(starts["order"]), float(starts["m"])) == (
        1000.0, 1e-3, "implicit_euler", 1, 1.0)


# -- the slides' numbers ---------------------------------------------------
@pytest.mark.parametrize("interval", [0.1, 0.5, 1.0])
def test_explicit_euler_gives_dahlquists_0_9_to_the_10(particle_fmu, interval):
    result = run(particle_fmu, interval=interval, k=1.0, h=0.1, y0=1.0, method="explicit_euler")
    assert result["y"][-1] == pytest.approx(0.9**10, rel=1e-14)


@pytest.mark.parametrize("interval", [0.1, 0.5, 1.0])
def test_implicit_euler_gives_1_1_to_the_minus_10(particle_fmu, interval):
    result = run(particle_fmu, interval=interval, k=1.0, h=0.1, y0=1.0, method="implicit_euler")
    assert result["y"][-1] == pytest.approx(1.1**-10, rel=1e-14)


def test_explicit_euler_oscillates_for_hk_between_1_and_2(particle_fmu):
    y = run(particle_fmu, k=15.0, h=0.1, y0=1.0, method="explicit_euler")["y"]  # h k = 1.5
    assert np.all(np.sign(y[1:]) == -np.sign(y[:-1]))
    assert np.all(np.abs(y[1:]) < np.abs(y[:-1]))


def test_explicit_euler_past_hk_2_is_refused_at_its_first_step(particle_fmu):
    # h k = 3: each substep would double the distance from the line (never a state the FMU returns)
    result = run(particle_fmu, k=30.0, h=0.1, y0=1.0, method="explicit_euler")
    assert result["time"][-1] == 0.0 and np.all(result["y"] == 1.0)


def test_implicit_euler_is_monotone_and_bounded_at_hk_1e6(particle_fmu):
    y = run(particle_fmu, k=1e7, h=0.1, y0=1.0, method="implicit_euler")["y"]
    assert np.all(np.diff(y) <= 0) and np.all(y >= 0)
    np.testing.assert_allclose(y, (1 + 1e6) ** -np.arange(len(y)), rtol=1e-9)


# -- the slides' question: big k and big h ---------------------------------
F_MAX, EPS = 1e3, 1e-3
K_NEEDED = F_MAX / EPS


def test_implicit_euler_keeps_the_particle_within_eps_at_a_large_step(particle_fmu):
    result = run(particle_fmu, stop_time=1.0, interval=0.01, k=K_NEEDED, h=1e-2, fy=F_MAX, method="implicit_euler")
    assert np.all(result["substeps"][1:] == 1)  # one internal step of h = 1e-2 per communication step: h k = 1e4
    assert result["time"][-1] == pytest.approx(1.0)
    assert np.max(result["constraint_error"]) <= EPS * (1 + 1e-12)
    assert result["constraint_error"][-1] == pytest.approx(EPS, rel=1e-9)


def test_explicit_euler_fails_at_that_step(particle_fmu):
    result = run(particle_fmu, stop_time=1.0, interval=0.01, k=K_NEEDED, h=1e-2, fy=F_MAX, method="explicit_euler")
    assert result["time"][-1] < 1.0  # the run was stopped when the state overflowed


def test_explicit_euler_needs_h_below_2_over_k(particle_fmu):
    h = 1.0 / K_NEEDED  # h k = 1, inside the bound h k < 2
    result = run(particle_fmu, stop_time=2e-3, interval=1e-3, k=K_NEEDED, h=h, fy=F_MAX, method="explicit_euler")
    assert result["substeps"][-1] == 1000
    assert np.max(result["constraint_error"]) <= EPS * (1 + 1e-12)


# -- convergence against the analytic solution ------------------------------
@pytest.mark.parametrize("method", ["explicit_euler", "implicit_euler", "implicit_euler_newton"])
def test_first_order_methods_converge_with_order_one(particle_fmu, method):
    k, fy, y0 = 2.0, 5.0, 1.0
    steps = np.array([1e-2, 5e-3, 2.5e-3, 1.25e-3])  # h k <= 0.02: inside explicit Euler's bound
    exact = lib.ParticleOnLineFirstOrder(k=k, fy=fy).exact(np.array([0.0, y0]), 1.0)[1]
    errors = [abs(run(particle_fmu, interval=0.25, k=k, h=h, fy=fy, y0=y0, method=method)["y"][-1] - exact)
              for h in steps]
    assert fitted_order(steps, errors) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("method, order", [("explicit_euler", 1), ("symplectic_euler", 1), ("implicit_euler", 1),
                                           ("trapezoidal", 2), ("sdirk2", 2), ("bdf2", 2), ("extrapolated_euler", 2)])
def test_second_order_form_converges_with_each_methods_order(particle_fmu, method, order):
    k, m, y0 = 4.0, 1.0, 1.0
    steps = np.array([1e-2, 5e-3, 2.5e-3, 1.25e-3])
    errors = [abs(run(particle_fmu, interval=0.25, order=2, k=k, m=m, h=h, y0=y0, method=method)["y"][-1] - math.cos(2.0))
              for h in steps]
    assert fitted_order(steps, errors) == pytest.approx(order, abs=0.1)


# -- the FMU computes what the library computes -----------------------------
def library_run(*, order, method, k, h, m=1.0, c=0.0, start=(0.1, 0.5, 0.2, -0.3), force=(2.0, 30.0),
                t_end=0.5, interval=0.05, tolerance=0.0):
    stepper = lib.make_method(method)
    if order == 1:
        dynamics, state = lib.ParticleOnLineFirstOrder(k=k, fx=force[0], fy=force[1]), np.array(start[:2])
    else:
        system = lib.MassSpringSystem(lib.particle_on_line_scene(k=k, m=m, c=c))
        dynamics, state = system.bind(force), lib.SecondOrderState(np.array(start[:2]), np.array(start[2:]))
    times, states = lib.simulate(dynamics, state, stepper, t_end=t_end, interval=interval, h=h, tolerance=tolerance)
    if order == 1:
        return times, np.array([s[1] for s in states])
    return times, np.array([s.x[1] for s in states])


@pytest.mark.parametrize("order, method", [
    (1, "implicit_euler"), (1, "explicit_euler"), (1, "implicit_euler_newton"),
    (2, "implicit_euler"), (2, "explicit_euler"), (2, "symplectic_euler"), (2, "implicit_euler_newton"),
    (1, "trapezoidal"), (1, "sdirk2"), (1, "bdf2"), (2, "trapezoidal"), (2, "sdirk2"), (2, "bdf2"),
    (1, "extrapolated_euler"), (2, "extrapolated_euler"), (1, "rosenbrock"), (2, "rosenbrock"),
    (1, "dopri5"), (2, "dopri5"),
])
def test_fmu_results_equal_the_library_results(particle_fmu, order, method):
    params = dict(k=50.0, h=3e-3, m=2.0, c=0.5 if order == 2 else 0.0)
    times, expected = library_run(order=order, method=method, **params)
    result = simulate_fmu(str(particle_fmu), stop_time=0.5, output_interval=0.05, start_values=dict(
        order=order, method=method, x0=0.1, y0=0.5, vx0=0.2, vy0=-0.3, **params),
        input=np.array([(0.0, 2.0, 30.0)], dtype=[("time", float), ("fx", float), ("fy", float)]))
    np.testing.assert_allclose(result["time"], times, rtol=1e-12)
    np.testing.assert_allclose(result["y"], expected, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("method", ["implicit_euler", "sdirk2", "extrapolated_euler", "rosenbrock", "dopri5"])
def test_adaptive_fmu_results_equal_the_library_results(particle_fmu, order, method):
    params = dict(k=1e4 if order == 1 else 400.0, h=0.02, m=2.0, c=0.5 if order == 2 else 0.0, tolerance=1e-5)
    times, expected = library_run(order=order, method=method, **params)
    result = simulate_fmu(str(particle_fmu), stop_time=0.5, output_interval=0.05, start_values=dict(
        order=order, method=method, x0=0.1, y0=0.5, vx0=0.2, vy0=-0.3, **params),
        input=np.array([(0.0, 2.0, 30.0)], dtype=[("time", float), ("fx", float), ("fy", float)]))
    np.testing.assert_allclose(result["y"], expected, rtol=1e-13, atol=1e-15)
    assert np.all(np.diff(result["y"][:3]) != 0)


def test_order_one_velocity_outputs_are_the_rate_f_of_x(particle_fmu):
    result = run(particle_fmu, k=20.0, h=1e-3, y0=0.3, fx=1.5, fy=4.0)
    np.testing.assert_allclose(result["vx"], 1.5)
    np.testing.assert_allclose(result["vy"], 4.0 - 20.0 * result["y"], rtol=1e-12)
    np.testing.assert_allclose(result["constraint_error"], np.abs(result["y"]))


# -- tunable parameters and communication steps, by hand --------------------
def one_step_library(state, *, k, h, method, H, force=(0.0, 0.0)):
    dynamics = lib.ParticleOnLineFirstOrder(k=k, fx=force[0], fy=force[1])
    return lib.advance(dynamics, state, lib.make_method(method), H, h).state


@pytest.mark.parametrize("name, value", [("k", 5e4), ("h", 1e-4), ("method", "explicit_euler")])
def test_a_tunable_change_takes_effect_at_the_next_step(particle_unzipped, name, value):
    params = dict(k=1e3, h=1e-3, method="implicit_euler")
    fmu = Driven(particle_unzipped, start_values=dict(y0=1.0, **params))
    try:
        state = np.array([0.0, 1.0])
        for _ in range(3):
            assert fmu.step(0.01)
            state = one_step_library(state, H=0.01, **params)
        assert fmu.get("y") == pytest.approx(state[1], rel=1e-14)
        fmu.set(name, value)
        params[name] = value
        assert fmu.step(0.01)
        state = one_step_library(state, H=0.01, **params)
        assert fmu.get("y") == pytest.approx(state[1], rel=1e-14)
    finally:
        fmu.close()


def test_variable_communication_steps(particle_unzipped):
    sizes = [0.1, 0.03, 0.2, 0.0071, 0.5]
    fmu = Driven(particle_unzipped, start_values=dict(k=80.0, h=0.02, y0=1.0))
    try:
        state = np.array([0.0, 1.0])
        for size in sizes:
            assert fmu.step(size)
            state = one_step_library(state, k=80.0, h=0.02, method="implicit_euler", H=size)
            assert fmu.get("substeps") == lib.substep_count(size, 0.02)
            assert fmu.get("y") == pytest.approx(state[1], rel=1e-14)
    finally:
        fmu.close()


def test_two_instances_in_one_process_do_not_disturb_each_other(particle_unzipped):
    a = Driven(particle_unzipped, instance_name="a", start_values=dict(k=10.0, h=0.01, y0=1.0))
    b = Driven(particle_unzipped, instance_name="b", start_values=dict(k=1e4, h=0.05, y0=-2.0, method="implicit_euler_newton"))
    try:
        state_a, state_b = np.array([0.0, 1.0]), np.array([0.0, -2.0])
        for _ in range(5):
            assert a.step(0.1) and b.step(0.1)
            state_a = one_step_library(state_a, k=10.0, h=0.01, method="implicit_euler", H=0.1)
            state_b = one_step_library(state_b, k=1e4, h=0.05, method="implicit_euler_newton", H=0.1)
        assert (a.get("y"), b.get("y")) == (pytest.approx(state_a[1], rel=1e-14), pytest.approx(state_b[1], rel=1e-14))
    finally:
        a.close()
        b.close()


# -- bad input: refused with a message naming the variable and value --------
START_REFUSALS = [
    (dict(k=-1.0), ["`k`", "-1.0"]),
    (dict(k=math.inf), ["`k`", "inf"]),
    (dict(h=-1e-3), ["`h`", "-0.001"]),
    (dict(h=math.nan), ["`h`", "nan"]),
    (dict(m=-2.0), ["`m`", "-2.0"]),
    (dict(m=0.0, order=2), ["`m`", "0.0"]),
    (dict(m=math.nan, order=2), ["`m`", "nan"]),
    (dict(c=-0.5, order=2), ["`c`", "-0.5"]),
    (dict(method="rk4"), ["`method`", "'rk4'", "implicit_euler, explicit_euler, symplectic_euler, implicit_euler_newton"]),
    (dict(method="symplectic_euler", order=1), ["`method`", "symplectic_euler", "`order` = 2"]),
    (dict(order=3), ["`order`", "3"]),
    (dict(fx=math.nan), ["`fx`", "nan"]),
    (dict(fy=-math.inf), ["`fy`", "-inf"]),
    (dict(y0=math.nan), ["`y0`", "nan"]),
]


@pytest.mark.parametrize("start_values, expected", START_REFUSALS, ids=[str(s) for s, _ in START_REFUSALS])
def test_bad_start_value_is_refused_without_fatal(particle_unzipped, start_values, expected):
    fmu = Driven(particle_unzipped, start_values=start_values)
    try:
        assert not fmu.step(0.1)
        assert fmu.last_status == FMI_DISCARD
        assert fmu.refusals and all(text in fmu.refusals[-1] for text in expected), fmu.refusals
        assert fmu.time == 0.0
        fmu.get("y")  # the instance still answers
    finally:
        fmu.close()


MID_RUN_REFUSALS = [
    ("k", -5.0, ["`k`", "-5.0"]),
    ("k", math.nan, ["`k`", "nan"]),
    ("h", -1.0, ["`h`", "-1.0"]),
    ("m", -1.0, ["`m`", "-1.0"]),
    ("method", "Implicit_Euler", ["`method`", "'Implicit_Euler'", "valid methods"]),
    ("tolerance", -1e-3, ["`tolerance`", "-0.001"]),
    ("tolerance", math.nan, ["`tolerance`", "nan"]),
    ("max_work", 0.0, ["`max_work`", "0.0"]),
    ("fx", math.inf, ["`fx`", "inf"]),
    ("fy", math.nan, ["`fy`", "nan"]),
]


@pytest.mark.parametrize("name, value, expected", MID_RUN_REFUSALS, ids=[f"{n}={v}" for n, v, _ in MID_RUN_REFUSALS])
def test_bad_value_mid_run_is_refused_and_the_state_kept(particle_unzipped, name, value, expected):
    fmu = Driven(particle_unzipped, start_values=dict(k=100.0, y0=1.0, fy=3.0))
    try:
        assert fmu.step(0.1)
        before = {v: fmu.get(v) for v in ("x", "y", "vx", "vy", "constraint_error", "substeps")}
        fmu.set(name, value)
        assert not fmu.step(0.1)
        assert fmu.last_status == FMI_DISCARD
        assert all(text in fmu.refusals[-1] for text in expected), fmu.refusals
        assert {v: fmu.get(v) for v in before} == before
    finally:
        fmu.close()


@pytest.mark.parametrize("size", [0.0, -0.1, math.nan, math.inf])
def test_non_positive_communication_step_is_refused(particle_unzipped, size):
    fmu = Driven(particle_unzipped, start_values=dict(y0=1.0))
    try:
        assert fmu.step(0.1)
        y = fmu.get("y")
        assert not fmu.step(size)
        assert "communication step size must be > 0" in fmu.refusals[-1] and repr(size) in fmu.refusals[-1]
        assert fmu.get("y") == y
        assert fmu.step(0.1)  # a good step afterwards still works
    finally:
        fmu.close()


def test_explicit_blow_up_is_reported_with_hk_against_its_bound(particle_unzipped):
    fmu = Driven(particle_unzipped, start_values=dict(k=1e4, h=2.5e-4, y0=1.0, method="explicit_euler"))
    try:
        assert not fmu.step(0.1)  # 400 substeps, each multiplying the distance from the line by -1.5
        assert fmu.get("y") == 1.0  # the state kept
        message = fmu.refusals[-1]
        assert "grows a decaying mode" in message and "h*k = 2.5 " in message and "h*k <= 2" in message
        assert any("stability region" in w for w in fmu.warnings)
    finally:
        fmu.close()


def test_refusal_reaches_a_user_of_fmpy_simulate_without_debug_logging(particle_fmu):
    completed = subprocess.run(
        [sys.executable, "-m", "fmpy", "simulate", str(particle_fmu), "--start-values", "k", "-1"],
        capture_output=True, text=True, timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert "`k` must be >= 0, got -1.0" in completed.stderr


@pytest.mark.parametrize("method", ["trapezoidal", "bdf2", "explicit_euler"])
def test_tolerance_with_a_method_without_error_estimate_is_refused_naming_both(particle_unzipped, method):
    fmu = Driven(particle_unzipped, start_values=dict(k=100.0, y0=1.0, method=method, h=1e-3))
    try:
        assert fmu.step(0.1)
        y = fmu.get("y")
        fmu.set("tolerance", 1e-4)
        assert not fmu.step(0.1)
        assert fmu.last_status == FMI_DISCARD
        assert all(text in fmu.refusals[-1] for text in ["`tolerance` = 0.0001", f"'{method}'", "no error estimate", "sdirk2"]), fmu.refusals
        assert fmu.get("y") == y
        fmu.set("tolerance", 0.0)  # back to fixed steps: the instance goes on
        assert fmu.step(0.1)
    finally:
        fmu.close()


def test_the_closed_form_path_is_exempt_from_the_work_limit(particle_unzipped):
    """10^9 substeps of 1e-9 s cost one closed-form evaluation, however small `max_work` is."""
    fmu = Driven(particle_unzipped, start_values={"k": 10.0, "y0": 1.0, "h": 1e-9, "max_work": 1.0})
    try:
        assert fmu.step(1.0), fmu.refusals
        assert fmu.get("substeps") == 10**9
    finally:
        fmu.close()


def test_a_substep_count_beyond_counting_is_refused_naming_h(particle_unzipped):
    fmu = Driven(particle_unzipped, start_values={"k": 10.0, "h": 1e-300})
    try:
        assert not fmu.step(1e300)
        assert "(H / h overflows); raise `h`" in fmu.refusals[-1] and "internal error" not in fmu.refusals[-1]
    finally:
        fmu.close()

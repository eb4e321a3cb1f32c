"""Finite but extreme inputs are stepped or refused with a reason, never an "internal error" (issue 26's rerun)."""

from __future__ import annotations

import json

import pytest

from fmu_src.mass_spring import MassSpring
from fmu_src.particle_on_line import ParticleOnLine
from tests.helpers import initialized


def last_message(slave) -> str:
    return slave.log_queue[-1].msg if slave.log_queue else ""


#: (slave, its values, the communication steps taken, a phrase the refusal names, or None: each step is taken)
CASES = [
    # a penalty energy past 1e308 (y0^2 overflowed in Python's float power): the guard refuses the step
    (ParticleOnLine, dict(y0=1e200, tolerance=1e-6), [0.001], None),
    # an adaptive step of 5e-324 s: H / h overflows
    (ParticleOnLine, dict(h=5e-324, tolerance=1e-3), [0.5], "than can be counted"),
    (MassSpring, dict(scene="chain:10", h=5e-324, tolerance=1e-3), [0.5], "than can be counted"),
    # a max_work of 1e300 allows more trials and CG iterations than the kernels' int64 counts
    (MassSpring, dict(scene="chain:10", max_work=1e300, tolerance=1e-3), [0.1], None),
    (MassSpring, dict(scene="cloth:30", max_work=1e300), [0.01], None),
]


@pytest.mark.parametrize("cls, values, steps, refusal", CASES,
                         ids=[f"{cls.__name__}-{'-'.join(map(str, values.values()))}" for cls, values, _, _ in CASES])
def test_an_extreme_input_is_stepped_or_refused_with_its_reason(cls, values, steps, refusal):
    slave, time = initialized(cls, **values), 0.0
    for step in steps:
        taken = slave.do_step(time, step)
        message = last_message(slave)
        assert "internal error" not in message, message
        if refusal is not None:
            assert not taken and refusal in message, message
            return
        time += step if taken else 0.0


@pytest.mark.parametrize("fx", [0.0, -10.0])
def test_an_extrapolation_step_shrunk_below_the_smallest_float_is_refused_not_divided_by(fx):
    # k = 1e300 and steps of 5e-324 s: the controller's proposal underflows to 0 (with a force, the second
    # step's trial did too, and the step's growth divided by it: the attacks' rerun of 2026-12-18)
    slave = initialized(ParticleOnLine, k=1e300, method="extrapolated_euler", tolerance=1e-3, fx=fx)
    for time in (0.0, 5e-324):
        slave.do_step(time, 5e-324)
        assert "internal error" not in last_message(slave), last_message(slave)


def test_a_state_is_not_restored_into_an_instance_whose_initialization_was_refused():
    # the attacks' sequence: a state saved, fmi2Reset (a new instance), an initialization refused (bdf2 has no
    # error estimate for `tolerance`), the state restored: it was taken, cleared the refusal, and the next
    # step ended in "internal error TypeError" after changing `substeps`
    from fmu_src.mass_spring import MassSpring

    saved = initialized(MassSpring)
    assert saved.do_step(0.0, 0.01)
    state = saved._get_fmu_state()
    slave = MassSpring(instance_name="reset")
    slave.method, slave.tolerance = "bdf2", 1e-3
    slave.setup_experiment(0.0, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert slave._refusal is not None
    slave._set_fmu_state(state)
    assert "the instance is not initialized" in slave._restore_refused
    assert not slave.do_step(0.01, 0.01)
    assert "internal error" not in last_message(slave) and slave.substeps == 0


# -- outputs beyond double precision: refused, never OK with an infinite output (issue 26, rule 5) -----------

def refusal_of_initialization(cls, **values) -> str:
    slave = cls(instance_name="extreme")
    for name, value in values.items():
        setattr(slave, name, value)
    slave.setup_experiment(0.0, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert slave._refusal is not None, "the initialization was taken"
    return slave._refusal


def pendulum_file(folder, *, stiffness=1e3, velocity=None, rest_length=None, damping=None, gravity=None) -> str:
    """A scene file of one particle hanging 1 m below a pinned one on a spring of ``stiffness`` N/m (a list: a
    chain of springs of those stiffnesses, 1 m apart, the handle at its end), with the extreme value given."""
    stiffnesses = stiffness if isinstance(stiffness, list) else [stiffness]
    n = len(stiffnesses) + 1
    particles = {"position": [[0, 0, -i] for i in range(n)], "mass": 1, "pinned": [0]}
    if velocity is not None:
        particles["velocity"] = velocity
    springs = {"pairs": [[i, i + 1] for i in range(n - 1)], "stiffness": stiffnesses, "rest_length": rest_length}
    if damping is not None:
        springs["damping"] = damping
    scene = {"particles": particles, "springs": springs, "handle": n - 1}
    if gravity is not None:
        scene["gravity"] = gravity
    path = folder / "pendulum.json"
    path.write_text(json.dumps(scene))
    return str(path)


def test_a_rate_beyond_double_precision_refuses_the_initialization_naming_the_start():
    # order 1 publishes vy = fy - k y: at y0 = 1e306, k = 1e3 it was -inf, with OK
    refusal = refusal_of_initialization(ParticleOnLine, y0=1e306)
    assert "`y0`" in refusal and "double precision" in refusal


def test_a_velocity_beyond_double_precision_refuses_a_scene_files_initialization(tmp_path):
    # a scene file's velocity of 1e200 m/s: the kinetic energy read inf before any step
    scene = pendulum_file(tmp_path, velocity=[[0, 0, 0], [0, 0, 1e200]])
    refusal = refusal_of_initialization(MassSpring, scene=scene)
    assert "particles.velocity" in refusal and "kinetic energy" in refusal


def test_a_denormal_rest_length_is_refused_naming_the_spring(tmp_path):
    # 5e-324 m made every strain infinite (max_strain = inf with OK)
    scene = pendulum_file(tmp_path, rest_length=5e-324)
    refusal = refusal_of_initialization(MassSpring, scene=scene)
    assert "springs.rest_length" in refusal and "5e-324" in refusal


def test_a_closed_form_step_whose_energy_overflows_is_refused_and_the_state_kept():
    # particle_on_line's closed form at fx = 1e300 N: v = 1e299 m/s is finite, its kinetic energy was inf, with OK
    slave = initialized(MassSpring, scene="particle_on_line", fx=1e300)
    assert not slave.do_step(0.0, 0.1)
    assert "double precision" in last_message(slave)
    slave.observe()
    assert (slave.x, slave.vx, slave.kinetic_energy) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("record", [" ", "\t", "point\x01"])
def test_a_blank_record_name_or_one_with_a_control_character_is_refused(record):
    # these made files of those names in the host's working directory
    refusal = refusal_of_initialization(MassSpring, record=record)
    assert "`record`" in refusal


def test_a_state_with_a_start_time_of_minus_infinity_is_refused():
    from fmu_src.drag_controller import DragController
    slave = initialized(DragController)
    state = slave._get_fmu_state()
    state["internal"]["start_time"] = float("-inf")
    slave._set_fmu_state(state)
    assert slave._restore_refused is not None and "start_time" in slave._restore_refused


def test_gravity_whose_energies_overflow_is_refused_at_initialization_naming_it(tmp_path):
    # gravity of 1e300 m/s^2 was refused at every step with "not physical ... reduce `h`", which could not help
    scene = pendulum_file(tmp_path, gravity=[0, 0, -1e300])
    refusal = refusal_of_initialization(MassSpring, scene=scene)
    assert "gravity" in refusal and "double precision" in refusal


def test_a_force_input_whose_energy_overflows_is_refused_naming_it():
    slave = initialized(MassSpring, scene="chain:3", fx=1e300)
    assert not slave.do_step(0.0, 0.01)
    assert "force input of 1e+300 N" in last_message(slave)


# -- springs too stiff for the masses they move: refused naming the spring (issue 26, finite garbage) --------

def dumbbell(folder, stiffness: float, **values):
    """Two 1 kg particles joined by a spring of ``stiffness`` N/m, hung from a pin by a spring of 0 N/m: a rigid
    body carried by its masses alone, falling under gravity (the spread check sees one stiffness only)."""
    return pendulum_file(folder, stiffness=[0.0, stiffness], gravity=[0, 0, -9.81], **values)


def dumbbell_refusal(folder, stiffness: float, damping=None, **values) -> str:
    """The refusal of the dumbbell's first communication step of 0.01 s (MassSpring set to ``values``)."""
    slave = initialized(MassSpring, scene=dumbbell(folder, stiffness, damping=damping), **values)
    assert not slave.do_step(0.0, 0.01)
    return last_message(slave)


@pytest.mark.parametrize("stiffness", [1e28, 1e50, 1e100, 1e150, 1e200, 1e300])
def test_a_spring_too_stiff_for_the_masses_it_moves_is_refused_naming_it(tmp_path, stiffness):
    # was "the implicit matrix is singular ...; reduce `h`" (1e150: the springs' round-off), which cannot help
    refusal = dumbbell_refusal(tmp_path, stiffness)
    assert f"spring 1 of {stiffness:g} N/m (particles 1-2) is stiffer than double precision carries beside the 2 kg" \
        in refusal, refusal


@pytest.mark.parametrize("method", ["implicit_euler", "bdf2", "sdirk2", "trapezoidal", "extrapolated_euler",
                                    "rosenbrock"])
def test_a_spring_a_linearized_step_cannot_carry_beside_its_masses_is_refused_not_returned_wrong(tmp_path, method):
    # 1e24 N/m at h = 1e-3: the dumbbell fell 2-46% off its free fall in 0.2 s (by method), every step with OK
    refusal = dumbbell_refusal(tmp_path, 1e24, method=method)
    assert "reduce `h` to 1.18e-05 s or less" in refusal, refusal


def test_the_step_the_refusal_names_carries_the_spring_to_its_free_fall(tmp_path):
    # implicit Euler's exact free fall from rest, n substeps of dt: z0 - g dt^2 n (n + 1) / 2 (the link rigid)
    scene = dumbbell(tmp_path, 1e22)
    h = float(dumbbell_refusal(tmp_path, 1e22).split("reduce `h` to ")[1].split()[0])
    slave = initialized(MassSpring, scene=scene, h=h)
    for step in range(5):
        assert slave.do_step(0.01 * step, 0.01), last_message(slave)
    slave.observe()
    n, dt = 5 * slave.substeps, 0.01 / slave.substeps
    assert slave.z + 2.0 == pytest.approx(-9.81 * dt * dt * n * (n + 1) / 2, rel=1e-2)


def test_a_spring_damping_too_large_for_the_masses_it_moves_is_refused_naming_it(tmp_path):
    # 1e18 N s/m at h = 1e-3 (h c / m = 5e14): the fall was 5.5% off in 0.2 s, with OK
    refusal = dumbbell_refusal(tmp_path, 1e3, damping=[0.0, 1e18])
    assert "spring 1 of 1000 N/m and 1e+18 N s/m" in refusal, refusal


@pytest.mark.parametrize("method", ["implicit_euler_newton", "esdirk4"])  # (numpy's dense LU, the kernels' LU)
def test_a_newton_methods_refusal_of_a_spring_too_stiff_for_its_masses_names_it(tmp_path, method):
    # was "dense solve did not converge: ... relative residual inf" and "the implicit matrix is singular; reduce `h`"
    refusal = dumbbell_refusal(tmp_path, 1e300, method=method)
    assert "spring 1 of 1e+300 N/m (particles 1-2) is stiffer than double precision carries" in refusal, refusal

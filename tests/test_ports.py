"""Coupling ports (issue 23): a motion port is a prescribed degree of freedom, its reaction conserves momentum,
force ports load their own particles, and every new field is checked by name."""

from __future__ import annotations

import json

import numpy as np
import pytest

from integrator import METHODS, MassSpringSystem, Scene, SceneError, SecondOrderState, Springs, execute, make_method
from integrator.model.builders import load_scene, scene_from_dict
from integrator.model.ports import PortLedger, driven
from integrator.model.scene import Port
from integrator.stepping.execute import plan_interval

# (BDF2 starts again each interval; explicit Euler is unstable on the stiff tether at any step)
ONE_STEP_METHODS = [name for name in METHODS if name not in ("bdf2", "explicit_euler")]


def damped_chain(n=6, k=1e3, c=0.7, mass=0.2, gravity=None, axis=0):
    """``n`` particles 0.1 m apart along -``axis``, particle 0 a motion port: linear as long as it is stretched."""
    positions = np.zeros((n, 3))
    positions[:, axis] = -0.1 * np.arange(n)
    scene = Scene(mass=np.full(n, mass), pinned=np.zeros(n, bool), dim=3,
                  springs=Springs.create([[i, i + 1] for i in range(n - 1)], k, 0.1), linear_damping=c,
                  gravity=gravity, ports=(Port("top", 0, "motion"),))
    return MassSpringSystem(scene), positions


def steady_drag(system, positions, speed, axis=0):
    """The exact motion of the chain dragged at ``speed`` along ``axis``: rigid, each spring stretched by
    what it pulls behind it (the linear damping, and the weight where gravity is along the axis)."""
    scene = system.scene
    n, c, k = scene.n_particles, scene.linear_damping, float(scene.springs.stiffness[0])
    weight = 0.0 if scene.gravity is None else -float(scene.mass[1] * scene.gravity[axis])
    x = positions.copy()
    for j in range(n - 1):
        pulled = (n - 1 - j) * (c * speed + weight)  # the damping and weight of the particles behind spring j
        x[j + 1, axis] = x[j, axis] - 0.1 - pulled / k
    v = np.zeros_like(x)
    v[:, axis] = speed
    return SecondOrderState(x.ravel(), v.ravel())


def stepped(system, state, method, H=0.05, h=1e-3, drag=None, tolerance=0.0):
    dynamics = system.bind(drag)
    scheme = make_method(method)
    plan = plan_interval(dynamics, state, scheme, H, h, tolerance=tolerance)
    return execute(plan, dynamics, state, scheme, H)


# -- the prescribed motion -----------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
def test_a_motion_port_follows_its_input_exactly(method):
    system, positions = damped_chain()
    start = driven(system, system.initial_state(positions), [[0.2, -0.1, 0.3]], [[0.5, 0.25, -1.0]])
    result = stepped(system, start, method)
    np.testing.assert_allclose(result.state.x[:3], [0.2 + 0.025, -0.1 + 0.0125, 0.3 - 0.05], rtol=0, atol=1e-13)
    np.testing.assert_array_equal(result.state.v[:3], [0.5, 0.25, -1.0])


def test_driven_leaves_the_state_it_was_given():
    system, positions = damped_chain()
    state = system.initial_state(positions)
    x = state.x.copy()
    driven(system, state, [[1.0, 2.0, 3.0]], [[1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(state.x, x)


def test_a_motion_port_is_not_solved_for():
    system, _ = damped_chain(n=4)
    assert system.free_dofs.tolist() == list(range(3, 12))


def test_a_motion_ports_mass_may_be_zero():
    scene = Scene(mass=[0.0, 1.0], pinned=np.zeros(2, bool), dim=3, springs=Springs.create([[0, 1]], 10.0, 1.0),
                  ports=(Port("top", 0, "motion"),))
    assert scene.prescribed.tolist() == [True, False]


# -- the reaction ----------------------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
def test_the_reaction_of_a_steady_drag_is_the_damping_it_overcomes(method):
    """Dragged at constant speed, a linearly damped chain (linear springs along it) moves rigidly: every
    method is exact on that motion, and both forces are the damping of the five particles behind."""
    system, positions = damped_chain()
    start = steady_drag(system, positions, 0.5)
    result = stepped(system, start, method)
    mean, end = system.derived(PortLedger).reactions(start, result.state, 0.05)
    expected = [-5 * 0.7 * 0.5, 0.0, 0.0]
    np.testing.assert_allclose(mean[0], expected, rtol=0, atol=1e-10)
    np.testing.assert_allclose(end[0], expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("method", ["implicit_euler", "rosenbrock", "esdirk4"])
def test_the_reaction_of_a_chain_lifted_steadily_is_its_weight_and_damping(method):
    system, positions = damped_chain(gravity=[0.0, 0.0, -9.81], axis=2)
    start = steady_drag(system, positions, 0.3, axis=2)
    result = stepped(system, start, method)
    mean, end = system.derived(PortLedger).reactions(start, result.state, 0.05)
    expected = -5 * (0.7 * 0.3 + 0.2 * 9.81)
    np.testing.assert_allclose(mean[0], [0.0, 0.0, expected], rtol=0, atol=1e-9)
    np.testing.assert_allclose(end[0], [0.0, 0.0, expected], rtol=0, atol=1e-9)


def swinging_tether():
    """pipelines/tether.json dragged sideways: a stiff chain swinging under a heavy load (nonlinear)."""
    setup = load_scene("pipelines/tether.json")
    system = MassSpringSystem(setup.scene)
    return system, system.initial_state(setup.positions, setup.velocities)


@pytest.mark.parametrize("method", ONE_STEP_METHODS)
def test_the_mean_reaction_conserves_momentum_across_communication_steps(method):
    """Over the same substeps, one communication step of 0.05 s hands the driver exactly the impulse that
    50 steps of 1 ms do (the mean is an impulse, not a sample): nothing is lost at the coupling."""
    system, state = swinging_tether()
    ledger = system.derived(PortLedger)
    speed = [[2.0, 0.0, 0.5]]

    def run(H, steps, state=state):
        impulse, t = np.zeros(3), 0.0
        for _ in range(steps):
            start = driven(system, state, [np.array(speed[0]) * t], speed)
            state = stepped(system, start, method, H=H, h=1e-3).state
            impulse += H * ledger.reactions(start, state, H)[0][0]
            t += H
        return impulse, state

    coarse, coarse_state = run(0.05, 1)
    fine, fine_state = run(1e-3, 50)
    np.testing.assert_allclose(coarse_state.x, fine_state.x, rtol=0, atol=1e-12)  # (the same substeps)
    np.testing.assert_allclose(coarse, fine, rtol=1e-9, atol=1e-9)
    assert np.abs(coarse).max() > 1.0  # (the tether pulls: a real impulse)


def test_the_mean_reaction_approaches_the_force_integral_as_the_step_shrinks():
    """The impulse over 0.05 s converges to the integral of the end force sampled at every fine step."""
    system, state = swinging_tether()
    ledger = system.derived(PortLedger)
    speed = np.array([[2.0, 0.0, 0.0]])
    errors = []
    for h in (1e-3, 2.5e-4):
        current, t, integral = state, 0.0, np.zeros(3)
        start = driven(system, state, speed * 0, speed)
        previous_end = ledger.port_forces(start)[0]
        for _ in range(round(0.05 / h)):
            step_start = driven(system, current, speed * t, speed)
            current = stepped(system, step_start, "rosenbrock", H=h, h=h).state
            end = ledger.port_forces(current)[0]
            integral += 0.5 * h * (previous_end + end)
            previous_end, t = end, t + h
        mean, _ = ledger.reactions(start, stepped(system, start, "rosenbrock", H=0.05, h=h).state, 0.05)
        errors.append(np.abs(mean[0] - integral / 0.05).max())
    assert errors[1] < 0.25 * errors[0] or errors[1] < 1e-9


def test_the_contacts_impulses_add_up_to_the_momentum_balance():
    """A chain pinned at its top and driven at its bottom: the driver's and the anchor's impulses add up
    to the free particles' momentum change less their weights, exactly, whatever the split."""
    n = 5
    positions = np.zeros((n, 3))
    positions[:, 2] = -0.1 * np.arange(n)
    pinned = np.zeros(n, bool)
    pinned[0] = True
    scene = Scene(mass=np.full(n, 0.1), pinned=pinned, dim=3,
                  springs=Springs.create([[i, i + 1] for i in range(n - 1)], 500.0, 0.1),
                  gravity=[0.0, 0.0, -9.81], ports=(Port("bottom", n - 1, "motion"),))
    system = MassSpringSystem(scene)
    start = driven(system, system.initial_state(positions), [positions[-1]], [[0.3, 0.0, -0.2]])
    H = 0.05
    after = stepped(system, start, "implicit_euler", H=H).state
    impulses = system.derived(PortLedger).contact_impulses(start, after, H)
    free = ~scene.prescribed
    momentum = (scene.mass[free, None] * (after.v - start.v).reshape(n, 3)[free]).sum(axis=0)
    weights = H * scene.mass[free].sum() * np.array([0.0, 0.0, -9.81])
    np.testing.assert_allclose(impulses.sum(axis=0), momentum - weights, rtol=0, atol=1e-13)
    assert np.abs(impulses[0]).max() > 1e-3 and np.abs(impulses[1]).max() > 1e-3  # (both pull)


# -- energy: the driver's work is counted -------------------------------------

def test_the_drivers_work_balances_an_undamped_spring_pulled_steadily():
    scene = Scene(mass=[0.0, 1.0], pinned=np.zeros(2, bool), dim=3, springs=Springs.create([[0, 1]], 100.0, 1.0),
                  ports=(Port("top", 0, "motion"),))
    system = MassSpringSystem(scene)
    start = driven(system, system.initial_state([[0, 0, 0], [0, 0, -1]]), [[0, 0, 0]], [[0, 0, 1.0]])
    after = stepped(system, start, "rosenbrock", H=1e-3, h=1e-4).state
    gain, scale = system.energy_balance(start, after)
    work = system.drive_work(start, after)
    assert work > 0  # (the driver pulls the spring up: it puts energy in)
    assert abs(gain) < 1e-3 * work  # (without the driver's work, the balance would miss all of it)


@pytest.mark.parametrize("method", ["implicit_euler", "rosenbrock", "sdirk2", "esdirk4"])
def test_a_hard_drive_of_a_stiff_tether_is_not_refused(method):
    """The guard counts the driver's work: a fast drive of a stiff tether is taken in full steps."""
    system, state = swinging_tether()
    speed = [[5.0, 0.0, 2.0]]
    for step in range(10):
        start = driven(system, state, [np.array(speed[0]) * 0.05 * step], speed)
        result = stepped(system, start, method, H=0.05, h=1e-3)
        assert result.rejected_steps == 0
        state = result.state


# -- force ports -----------------------------------------------------------------

def test_force_ports_load_their_own_particles():
    scene = Scene(mass=[1.0, 2.0, 4.0], pinned=np.zeros(3, bool), dim=3,
                  ports=(Port("a", 2, "force"), Port("b", 0, "force"), Port("c", 1, "probe")))
    system = MassSpringSystem(scene)
    assert scene.loaded_particles.tolist() == [2, 0]
    force = system.forces(np.zeros(9), np.zeros(9), [[4.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_array_equal(force.reshape(3, 3), [[0, 1, 0], [0, 0, 0], [4, 0, 0]])


@pytest.mark.parametrize("method", ["implicit_euler", "rosenbrock", "dopri5"])
def test_force_ports_move_their_particles_compiled_and_in_numpy(method):
    """Free particles pushed by constant forces: x = F t^2 / (2 m), on whatever path the plan takes."""
    scene = Scene(mass=[1.0, 2.0], pinned=np.zeros(2, bool), dim=3,
                  ports=(Port("a", 0, "force"), Port("b", 1, "force")))
    system = MassSpringSystem(scene)
    result = stepped(system, system.initial_state(np.zeros((2, 3))), method, H=0.1, h=0.01,
                     drag=[[1.0, 0.0, 0.0], [0.0, 0.0, -2.0]])
    np.testing.assert_allclose(result.state.v.reshape(2, 3), [[0.1, 0, 0], [0, 0, -0.1]], rtol=1e-12, atol=1e-15)


def test_a_load_of_the_wrong_size_is_refused():
    scene = Scene(mass=[1.0, 2.0], pinned=np.zeros(2, bool), dim=3,
                  ports=(Port("a", 0, "force"), Port("b", 1, "force")))
    with pytest.raises(ValueError, match="force for each of the 2 loaded particle"):
        MassSpringSystem(scene).bind([1.0, 0.0, 0.0])


# -- checks ------------------------------------------------------------------------

def scene_file(**changes) -> dict:
    data = {"particles": {"position": [[0, 0, 0], [0, 0, -1], [0, 0, -2]], "mass": 1, "pinned": [2]},
            "springs": {"pairs": [[0, 1], [1, 2]], "stiffness": 100, "rest_length": None},
            "ports": [{"name": "top", "particle": 0, "drive": "motion"}],
            "probes": [{"name": "mid", "particle": 1}]}
    data.update(changes)
    return data


def test_a_scene_file_with_ports_needs_no_handle():
    scene = scene_from_dict(scene_file()).scene
    assert [(p.name, p.particle, p.kind) for p in scene.ports] == [("top", 0, "motion"), ("mid", 1, "probe")]
    assert scene.handle is None


@pytest.mark.parametrize("changes, said", [
    ({"ports": [{"name": "1top", "particle": 0, "drive": "motion"}]}, "`ports.name` must be a name"),
    ({"ports": [{"name": "top.x", "particle": 0, "drive": "motion"}]}, "`ports.name` must be a name"),
    ({"ports": [{"name": "top", "particle": 2, "drive": "motion"}]}, "is particle 2, which is pinned"),
    ({"ports": [{"name": "top", "particle": 7, "drive": "force"}]}, "`ports.particle` of port `top` must be a particle index 0..2"),
    ({"ports": [{"name": "top", "particle": 0, "drive": "push"}]}, "`ports.drive` of port 'top' must be one of force, motion"),
    ({"ports": [{"name": "top", "particle": 0}]}, "`ports.drive` is missing"),
    ({"ports": [{"name": "top", "particle": 0, "drive": "force", "gain": 2}]}, "unknown scene field(s) `ports.gain`"),
    ({"probes": [{"name": "top", "particle": 1}]}, "`ports.name` 'top' is given twice"),
    ({"probes": [{"name": "mid", "particle": 0}]}, "`ports.particle` 0 has two ports, 'top' and 'mid'"),
    ({"ports": {"name": "top"}}, "`ports` must be a list of objects"),
    ({"ports": [{"name": "top", "particle": True, "drive": "force"}]}, "`ports.particle` of port 'top' must be a particle index"),
    ({"handle": 1}, "`handle` = 1 is not a force port's particle"),
])
def test_a_bad_port_is_refused_naming_the_field(changes, said):
    with pytest.raises(SceneError) as refused:
        scene_from_dict(scene_file(**changes))
    assert said in str(refused.value)


def test_a_scene_without_ports_still_needs_its_handle():
    data = scene_file()
    del data["ports"], data["probes"]
    with pytest.raises(SceneError, match="`scene.handle` is missing"):
        scene_from_dict(data)


def test_the_shipped_tether_hangs_at_rest():
    system, state = swinging_tether()
    force = system.forces(state.x, state.v)
    assert np.abs(force[system.free_dofs]).max() < 1e-8
    assert json.loads(open("pipelines/tether.json").read())["ports"][0]["drive"] == "motion"


def test_a_driven_linear_scene_steps_its_intervals_rather_than_powering_them():
    """The matrix power would take a whole interval as one step, and the driver's work over it by the
    trapezoidal rule of its ends is no bound on the energy: a linear scene with a motion port is stepped."""
    n = 8
    positions = np.zeros((n, 3))
    positions[:, 2] = -0.1 * np.arange(n)
    scene = Scene(mass=np.full(n, 0.1), pinned=np.zeros(n, bool), dim=3,
                  springs=Springs.create([[i, i + 1] for i in range(n - 1)], 500.0, 0.0), gravity=[0, 0, -9.81],
                  linear_damping=0.05, ports=(Port("top", 0, "motion"),))
    system = MassSpringSystem(scene)
    assert system.linear
    state, t = system.initial_state(positions), 0.0
    for _ in range(10):
        start = driven(system, state, [state.x[:3]], [[2.0 * np.cos(t), 0.0, np.sin(3 * t)]])
        dynamics, scheme = system.bind(), make_method("implicit_euler")
        plan = plan_interval(dynamics, start, scheme, 1.0, 1e-3, history=system.interval_history)
        result = execute(plan, dynamics, start, scheme, 1.0, history=system.interval_history)
        assert result.path != "lti_power" and result.rejected_steps == 0
        state, t = result.state, t + 1.0

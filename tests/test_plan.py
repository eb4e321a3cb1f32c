"""The plan: a value that changes nothing, the executor that carries it out, and the decisions it owns."""

from __future__ import annotations

import json

import numpy as np
import pytest

import integrator as lib
from integrator.model.builders import chain, cloth
from integrator.linalg.policies import AMG_STIFFNESS_RATIO, LinearSolve
from integrator.stepping.plan import IntervalPath, Kernel


def linear_chain(n):
    """Zero rest lengths, no damping: constant Jacobians (a linear scene)."""
    setup = chain(n, stiffness=300.0, total_mass=0.2 * n, rest_length=0.0, linear_damping=0.1)
    system = lib.MassSpringSystem(setup.scene)
    return system, system.initial_state(setup.positions, np.full((n, 3), 0.05))


def test_asking_for_a_plan_twice_changes_nothing():
    # a mid-size linear scene's matrix power starts at the second interval stepped: a plan
    # that is only looked at must not count as one
    system, state = linear_chain(40)
    dynamics, method = system.bind((0.4, -0.2, 1.0)), lib.LinearizedImplicitEuler()
    first = lib.plan(dynamics, state, method, step=1e-4, substeps=1000)
    second = lib.plan(dynamics, state, method, step=1e-4, substeps=1000)
    assert first == second and first.interval is IntervalPath.STEPPING
    assert system.interval_history == set()


def test_an_executed_interval_is_remembered_by_the_callers_history_only():
    system, state = linear_chain(40)
    dynamics, method = system.bind((0.4, -0.2, 1.0)), lib.LinearizedImplicitEuler()
    mine: set = set()
    first = lib.advance(dynamics, state, method, 0.1, 1e-4, history=mine)
    second = lib.advance(dynamics, state, method, 0.1, 1e-4, history=mine)
    assert (first.path, second.path) == ("compiled_block_tridiagonal", "lti_power")
    assert len(mine) == 1 and system.interval_history == set()


def test_the_remembered_keys_are_plain_data_that_survive_json():
    system, state = linear_chain(40)
    history: set = set()
    lib.advance(system.bind((0.0, 0.0, 1.0)), state, lib.ExtrapolatedEuler(3), 0.1, 1e-4, history=history)
    (key,) = history
    restored = json.loads(json.dumps(sorted(history)))[0]
    identity, kind, step, substeps, settings = restored
    assert (tuple(identity), kind, step, substeps, tuple(map(tuple, settings))) == key
    assert tuple(identity) == ("extrapolated_euler", 3)  # not the default order: the key keeps it


def test_a_method_in_its_default_configuration_is_named_by_its_name_alone():
    assert lib.ExtrapolatedEuler().identity == "extrapolated_euler"
    assert lib.ExtrapolatedEuler(3).identity != lib.ExtrapolatedEuler(2).identity


def test_a_compiled_failure_reruns_the_plan_on_numpy_with_the_callers_max_work():
    # compressed springs with the exact Jacobian: an indefinite matrix, on which the kernels'
    # CG breaks down; the numpy path's CG runs to its last iteration before SuperLU takes
    # over, which the caller's max_work does not allow (the default would)
    setup = cloth(20)
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=False)
    state = system.initial_state(setup.positions * 0.5)
    dynamics, method = system.bind((0.0, 0.0, 0.0)), lib.LinearizedImplicitEuler()
    assert lib.plan(dynamics, state, method, step=0.05, substeps=2).kernel is Kernel.CG
    fallen = lib.advance(dynamics, state, method, 0.1, 0.05)
    assert fallen.compiled_failed and fallen.plan.kernel is None and fallen.path.startswith("cg")
    # (1e4 units pay for the compiled CG's iterations up to its breakdown, not for the numpy path's
    # CG, which runs on to the iterations its budget leaves before SuperLU would finish)
    with pytest.raises(lib.StepFailure, match=r"more than the \d+ that `max_work` leaves for them"):
        lib.advance(dynamics, state, method, 0.1, 0.05, max_work=1e4)


def test_a_cg_policy_takes_the_definite_jacobian_on_a_small_scene():
    setup = chain(10)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    method = lib.LinearizedImplicitEuler()
    on_cg = lib.plan(system.bind(), state, method, step=1e-3, substeps=1, solver=lib.ConjugateGradient())
    direct = lib.plan(system.bind(), state, method, step=1e-3, substeps=1)
    assert on_cg.definite_jacobian and not direct.definite_jacobian


def test_the_numpy_path_keeps_the_compiled_assembly_off():
    setup = cloth(51)  # 7 500 springs: compiled assembly where compiled code is allowed
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    method = lib.LinearizedImplicitEuler()
    assert lib.plan(system.bind(), state, method, step=1e-3, substeps=1).compiled_assembly
    assert not lib.plan(system.bind(), state, method, step=1e-3, substeps=1, compiled=False).compiled_assembly


def test_a_system_built_with_a_jacobian_choice_keeps_it_under_any_policy():
    setup = chain(10)
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=True)
    state = system.initial_state(setup.positions)
    assert lib.plan(system.bind(), state, lib.LinearizedImplicitEuler(), step=1e-3, substeps=1).definite_jacobian


@pytest.mark.parametrize("tolerance", [0.0, 1e-6])
def test_the_result_carries_the_plan_it_executed(tolerance):
    setup = chain(10)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    dynamics, method = system.bind((0.0, 1.0, 0.0)), lib.Rodas4()
    result = lib.advance(dynamics, state, method, 0.01, 1e-3, tolerance=tolerance)
    step, substeps = (1e-3, 0) if tolerance else (1e-3, 10)
    assert result.plan == lib.plan(dynamics, state, method, step=step, substeps=substeps, tolerance=tolerance)


@pytest.mark.parametrize("solver", [None, lib.DirectSolver(), lib.ConjugateGradient(rtol=1e-6)])
@pytest.mark.parametrize("method", ["implicit_euler", "symplectic_euler", "rosenbrock", "implicit_euler_newton"])
def test_a_remembered_plan_is_the_plan_made_afresh(method, solver):
    from integrator.stepping.plan import PlanMemory, _plan

    setup = chain(12)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    dynamics, stepper = system.bind((0.4, -0.2, 1.0)), lib.make_method(method)
    for tolerance in (0.0, 1e-6):
        arguments = dict(step=1e-3, substeps=4, solver=solver, tolerance=tolerance)
        first = lib.plan(dynamics, state, stepper, **arguments)
        assert lib.plan(dynamics, state, stepper, **arguments) is first  # (from the memory)
        assert first == _plan(dynamics, state, stepper, 1e-3, 4, False, solver, None, tolerance, None)
    assert len(system.derived(PlanMemory).plans) == 2


def test_each_policy_object_gets_its_own_plan():
    setup = chain(12)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    dynamics, method = system.bind((0.4, -0.2, 1.0)), lib.LinearizedImplicitEuler()
    direct = lib.plan(dynamics, state, method, step=1e-3, substeps=4, solver=lib.DirectSolver())
    by_cg = lib.plan(dynamics, state, method, step=1e-3, substeps=4, solver=lib.ConjugateGradient())
    assert direct.linear.solve is LinearSolve.DENSE and by_cg.linear.solve is LinearSolve.CG


# -- the work limit, priced per path (issue 26) ---------------------------------------------------
def falling_cloth():
    setup = cloth(20)
    system = lib.MassSpringSystem(setup.scene)
    return system.bind(), system.initial_state(setup.positions)


@pytest.mark.parametrize("compiled", [None, False])
def test_cg_iterations_past_what_max_work_leaves_refuse_the_interval(compiled):
    """compiled CG on cloth:20 cost 31 us per unit, 10x the price: its iterations were not priced at all."""
    dynamics, state = falling_cloth()
    method = lib.LinearizedImplicitEuler()
    chosen = lib.plan(dynamics, state, method, step=1e-3, substeps=10, compiled=compiled)
    base = 10 * lib.stepping.execute.work_per_substep(state, chosen.compiled, method=method)
    with pytest.raises(lib.StepFailure, match="the conjugate gradients took .* iterations, more than the"):
        lib.advance(dynamics, state, method, 0.01, 1e-3, compiled=compiled, max_work=base + 100.0)


@pytest.mark.parametrize("compiled", [None, False])
def test_cg_iterations_within_what_max_work_leaves_are_taken(compiled):
    dynamics, state = falling_cloth()
    result = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), 0.01, 1e-3, compiled=compiled, max_work=2e5)
    assert result.linear_iterations > 0 and "cg" in result.path


def test_a_step_of_more_stages_is_priced_by_its_stages():
    """RODAS4 on chain:1000 cost 13.7 us per unit (six solves a step, priced as one)."""
    setup = chain(100)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    euler_work = 10 * lib.stepping.execute.work_per_substep(state, True, method=lib.LinearizedImplicitEuler())
    lib.advance(system.bind(), state, lib.LinearizedImplicitEuler(), 0.01, 1e-3, max_work=2 * euler_work)
    with pytest.raises(lib.StepFailure, match="more than `max_work`"):
        lib.advance(system.bind(), state, lib.Rodas4(), 0.01, 1e-3, max_work=2 * euler_work)


def test_an_adaptive_interval_that_cannot_fit_is_refused_before_its_first_trial():
    """ParticleOnLine with k = 0.01, tolerance 1e-3, doStep(0, 1e4): refused after 55 s of trials."""
    system = lib.MassSpringSystem(lib.particle_on_line_scene(k=0.01))
    state = lib.SecondOrderState(np.array([0.0, 1.0]), np.zeros(2))
    with pytest.raises(lib.StepFailure, match=r"needs at least 10000000 steps of at most h = 0.001 s") as refused:
        lib.advance(system.bind((1.0, 0.0)), state, lib.Rodas4(), 1e4, 1e-3, tolerance=1e-3)
    assert refused.value.linear_iterations == 0


# -- the kernels' banded LU where the numpy path takes SuperLU ----------------------------------
def cloth_plan(width, solver=None, method=None):
    setup = cloth(width)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    return lib.plan(system.bind(), state, method or lib.LinearizedImplicitEuler(), step=1e-3, substeps=2,
                    solver=solver)


@pytest.mark.parametrize("width", [8, 18])  # bands of 101 and 221 diagonals: SuperLU on the numpy path
def test_a_band_up_to_the_compiled_limit_runs_on_the_kernels_banded_lu(width):
    chosen = cloth_plan(width)
    assert (chosen.linear.solve, chosen.kernel) == (LinearSolve.SPARSE_LU, Kernel.BANDED)


def test_a_wider_band_stays_with_superlu():
    """cloth:19 (band 233) under the direct policy (the auto policy takes CG from 1000 unknowns)."""
    chosen = cloth_plan(19, solver=lib.DirectSolver())
    assert (chosen.linear.solve, chosen.kernel) == (LinearSolve.SPARSE_LU, None)


def test_the_compiled_banded_lu_steps_a_superlu_scene_as_the_numpy_path():
    setup = cloth(8)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    dynamics, method = system.bind((0.5, 0.0, 0.0)), lib.Rodas4()
    compiled = lib.advance(dynamics, state, method, 0.02, 5e-3)
    reference = lib.advance(dynamics, state, method, 0.02, 5e-3, compiled=False)
    assert (compiled.path, reference.path) == ("compiled_banded", "sparse_lu")
    np.testing.assert_allclose(compiled.state.flat(), reference.state.flat(), rtol=0, atol=1e-11)


def test_a_substep_redone_in_pieces_is_refused_once_its_cg_iterations_pass_the_budget(monkeypatch):
    """A random spring graph's substep, halved down to 2**10 pieces of capped CG solves, ran for hours (issue 26):
    the iterations are counted after every piece, not at the end of the substep."""
    from integrator.stepping import execute

    pieces = []

    def failing(*args, **kwargs):
        pieces.append(args)
        raise lib.StepFailure("not physical (simulated)", linear_iterations=1000)

    monkeypatch.setattr(execute, "checked_step", failing)
    dynamics, state = falling_cloth()
    method = lib.LinearizedImplicitEuler()
    chosen = lib.plan(dynamics, state, method, step=1e-3, substeps=1, compiled=False)
    base = lib.stepping.execute.work_per_substep(state, False, method=method)
    units = execute.cg_iteration_units(dynamics.system)
    with pytest.raises(lib.StepFailure, match="a piece of .* the conjugate gradients took 3000 iterations"):
        lib.advance(dynamics, state, method, 1e-3, 1e-3, compiled=False, max_work=base + 2500 * units + 1e3)
    assert chosen.linear.solve.iterative and len(pieces) == 3


def stiff_cloth_plan(width: int, h: float, stiffness: float = 1e3):
    setup = cloth(width, stiffness=stiffness)
    system = lib.MassSpringSystem(setup.scene)
    return lib.plan(system.bind(), system.initial_state(setup.positions), lib.LinearizedImplicitEuler(), step=h,
                    substeps=1), system


def test_step_stiffness_is_the_stiffest_spring_over_the_lightest_free_mass_times_the_step_squared():
    _, system = stiff_cloth_plan(8, 1e-2, stiffness=2e3)
    lightest = system.mass_per_dof[system.free_dofs].min()
    assert system.step_stiffness(1e-2) == pytest.approx(1e-4 * 2e3 / lightest, rel=1e-12)


def test_a_mid_size_scene_stiff_at_its_step_gets_the_multigrid():
    plan, system = stiff_cloth_plan(32, 1 / 60)  # 3 066 unknowns, below AMG_MIN_SIZE
    assert system.step_stiffness(1 / 60) >= AMG_STIFFNESS_RATIO and plan.linear.solve is LinearSolve.CG_AMG


def test_the_same_scene_at_a_step_that_leaves_it_soft_keeps_jacobi():
    plan, system = stiff_cloth_plan(32, 1e-3)
    assert system.step_stiffness(1e-3) < AMG_STIFFNESS_RATIO and plan.kernel is Kernel.CG


def test_a_small_scene_keeps_jacobi_however_stiff_its_step():
    plan, system = stiff_cloth_plan(20, 1 / 60, stiffness=1e6)  # 1 194 unknowns: the V-cycle's fixed cost would not pay
    assert system.step_stiffness(1 / 60) > 1e3 * AMG_STIFFNESS_RATIO and plan.kernel is Kernel.CG

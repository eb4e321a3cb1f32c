"""Shared helpers of the test-suite (finite differences, order fits)."""

from __future__ import annotations

import numpy as np


def initialized(cls, *, instance_name: str = "test", **values):
    """A slave of class ``cls`` set to ``values`` and past fmi2ExitInitializationMode, in-process, as every
    host calls it (setup, enter, exit); fails if the initialization was refused."""
    slave = cls(instance_name=instance_name)
    for name, value in values.items():
        setattr(slave, name, value)
    slave.setup_experiment(0.0, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert slave._refusal is None, slave._refusal
    return slave


def finite_difference_jacobian(function, z: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central differences of ``function`` (R^n -> R^m) at ``z``: shape (m, n)."""
    columns = []
    for i in range(z.shape[0]):
        step = np.zeros_like(z)
        step[i] = eps * max(1.0, abs(z[i]))
        columns.append((function(z + step) - function(z - step)) / (2 * step[i]))
    return np.stack(columns, axis=1)


def fitted_order(step_sizes, errors) -> float:
    """Slope of log(error) against log(step size), least squares."""
    slope, _ = np.polyfit(np.log(step_sizes), np.log(errors), 1)
    return float(slope)


def reference_second_order(dynamics, state, t_end: float):
    """The state at ``t_end`` from scipy's DOP853 at rtol = atol = 1e-13 (flat ``(x, v)``)."""
    from scipy.integrate import solve_ivp

    y0 = state.flat()
    solution = solve_ivp(dynamics.first_order_rhs, (0.0, t_end), y0, method="DOP853", rtol=1e-13, atol=1e-13)
    assert solution.success, solution.message
    return solution.y[:, -1]


def cloth_matrices(width=20, tau=1 / 60):
    """The free-dof matrices of cloth:W at rest and after a step, and the system's kept hierarchy for ``tau``."""
    import integrator as lib
    from integrator.methods.core import LinearCache
    from integrator.model.builders import cloth

    setup = cloth(width)
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=True)
    dynamics = system.bind((0.0, 0.0, 1.0))
    state = system.initial_state(setup.positions)
    later = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), 0.05, tau / 4).state
    matrices = [system.free_system_matrix(system.evaluate(s.x, s.v, definite=True), tau) for s in (state, later)]
    return matrices, system.derived(LinearCache).multigrid_hierarchy(tau)

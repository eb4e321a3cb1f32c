"""Cloth at 10^3, 10^4, 10^5 particles: implicit Euler at h = 1/60, ratios measured in one process.

For each cloth:W (W^2 particles) it times, after a warm-up step, the median of
``--steps`` steps of

* this library's path as the MassSpring FMU runs large scenes (fixed sparsity
  pattern, values scattered by bincount, the springs' definite Jacobian,
  AutoSolver: warm-started Jacobi-CG with LU fallback), split into assembly
  (forces, Jacobians, system-matrix values) and the linear solve, with one
  sparse matrix-vector product of the system matrix as the unit;
* a straightforward vectorized scipy implementation of the same step (same
  kernels and Jacobian): COO triplets converted to CSR every step, the system
  matrix by sparse arithmetic, Jacobi-preconditioned CG from zero.

Goals (issue 4): time per step grows at most 1.5x faster than the particle
count; assembly at most 3 matrix-vector products; the step at most 2x the
solve; at least 5x faster than the straightforward version at 10^4 and 10^5.

Usage: python benchmarks/cloth_scaling.py [--widths 32 100 316] [--steps 3] [--out FILE]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import integrator as lib  # noqa: E402
from benchmarks.common import machine, write_json  # noqa: E402
from integrator.planner import CG_MAX_ITERATIONS, AutoSolver  # noqa: E402
from integrator.scenes import cloth  # noqa: E402

H = 1 / 60
RTOL = 1e-8  # CG tolerance of both contestants


def timed(function):
    start = time.perf_counter()
    value = function()
    return time.perf_counter() - start, value


def straightforward_step(system, state, drag):
    """The baseline: COO -> CSR every step, sparse arithmetic, Jacobi-CG from zero."""
    terms = system.force_terms(state.x, state.v, drag)
    f = sum(t.force.ravel() for t in terms)

    def coo(parts):
        parts = [p for p in parts if p is not None]
        if not parts:
            return sp.csr_matrix((system.ndof, system.ndof))
        return sp.coo_matrix((np.concatenate([p.values for p in parts]),
                              (np.concatenate([p.rows for p in parts]), np.concatenate([p.cols for p in parts]))),
                             shape=(system.ndof, system.ndof)).tocsr()

    K, D = coo(t.dfdx for t in terms), coo(t.dfdv for t in terms)
    free = system.free_dofs
    A = (sp.diags(system.mass_per_dof) - H * D - H * H * K).tocsr()[free][:, free]
    b = (H * (f + H * (K @ state.v)))[free]
    x, info = spla.cg(A, b, rtol=RTOL, maxiter=CG_MAX_ITERATIONS, M=sp.diags(1.0 / A.diagonal()))
    dv = np.zeros(system.ndof)
    dv[free] = x
    v = state.v + dv
    return lib.SecondOrderState(state.x + H * v, v)


def measure(width: int, steps: int) -> dict:
    setup = cloth(width)
    # as the MassSpring FMU does for large scenes: the definite Jacobian, so that CG applies
    system = lib.MassSpringSystem(setup.scene, definite_jacobian=True)
    drag = np.array([0.0, 0.0, 0.5])
    dynamics = system.bind(drag)
    solver, method = AutoSolver(rtol=RTOL), lib.LinearizedImplicitEuler()
    ours_state = baseline_state = system.initial_state(setup.positions)
    ours_state = lib.advance(dynamics, ours_state, method, H, H, solver=solver).state  # warm-up
    baseline_state = straightforward_step(system, baseline_state, drag)
    step_times, assembly_times, spmv_times, baseline_times, iterations = [], [], [], [], []
    for _ in range(steps):
        assembly, evaluation = timed(lambda: dynamics.evaluate(ours_state.x, ours_state.v))
        matrix_time, A = timed(lambda: system.free_system_matrix(evaluation, H))
        vector = np.ones(A.shape[0])
        spmv_times.append(min(timed(lambda: A @ vector)[0] for _ in range(5)))
        assembly_times.append(assembly + matrix_time)
        step_time, result = timed(lambda: lib.advance(dynamics, ours_state, method, H, H, solver=solver))
        step_times.append(step_time)
        iterations.append(result.linear_iterations)
        ours_state = result.state
        baseline_time, baseline_state = timed(lambda: straightforward_step(system, baseline_state, drag))
        baseline_times.append(baseline_time)
    step, assembly, spmv = statistics.median(step_times), statistics.median(assembly_times), statistics.median(spmv_times)
    return dict(width=width, particles=width * width, unknowns=int(system.free_dofs.size), step_seconds=step,
                assembly_seconds=assembly, spmv_seconds=spmv, solve_seconds=max(step - assembly, 1e-12),
                cg_iterations=int(statistics.median(iterations)), baseline_step_seconds=statistics.median(baseline_times),
                path=result.path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[32, 100, 316])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_cloth.json")
    args = parser.parse_args(argv)

    rows = [measure(w, args.steps) for w in args.widths]
    for previous, row in zip(rows, rows[1:]):
        growth = row["step_seconds"] / previous["step_seconds"]
        row["growth_vs_particle_ratio"] = growth / (row["particles"] / previous["particles"])
    result = {"machine": machine(),
              "h": H, "cg_rtol": RTOL, "rows": rows}
    write_json(args.out, result)
    print(f"machine: {result['machine']}; implicit Euler, h = 1/60, CG rtol {RTOL:g}")
    header = (f"{'particles':>9} {'step [ms]':>10} {'CG its':>7} {'assembly/spmv':>14} {'step/solve':>11} "
              f"{'baseline/ours':>14} {'growth/particles':>17}")
    print(header)
    for row in rows:
        growth = row.get("growth_vs_particle_ratio")
        print(f"{row['particles']:>9} {row['step_seconds'] * 1e3:>10.1f} {row['cg_iterations']:>7} "
              f"{row['assembly_seconds'] / row['spmv_seconds']:>14.1f} {row['step_seconds'] / row['solve_seconds']:>11.2f} "
              f"{row['baseline_step_seconds'] / row['step_seconds']:>14.2f} "
              f"{'' if growth is None else format(growth, '.2f'):>17}")
    print("goals: assembly/spmv <= 3, step/solve <= 2, baseline/ours >= 5 (10^4, 10^5), growth/particles <= 1.5")
    print(f"written to {args.out}")
    return 0 if all(math.isfinite(r["step_seconds"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

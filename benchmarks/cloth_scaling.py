"""Cloth at 10^3, 10^4, 10^5 particles: implicit Euler at h = 1/60, ratios measured in one process.

For each cloth:W (W^2 particles, the falling cloth dragged at a corner) it
times, after a warm-up step, the median of ``--steps`` steps of

* this library's step as the MassSpring FMU takes it (the planner's path:
  the definite spring Jacobian, and a compiled interval with Jacobi-CG inside
  on the matrix the kernel assembles, or multigrid-preconditioned CG from
  Python where that measured faster), at two CG tolerances: the one of the
  baseline (``--rtol``, default 1e-5, scipy's own) and the library's default
  policy (``AutoSolver``, rtol 1e-10);
* a straightforward vectorized scipy step of the same mathematics (same force
  kernels and Jacobian): COO triplets converted to CSR every step, the system
  matrix by sparse arithmetic, Jacobi-preconditioned CG from zero at scipy's
  default tolerance (rtol 1e-5);

and, inside the step, its assembly: the compiled kernels' forces, spring
Jacobian blocks and free-dof CSR values of ``M - h df/dv - h^2 df/dx`` (the
same calls the compiled interval makes), in units of one sparse
matrix-vector product of that matrix (scipy's).

Goals (issue "Compiled stepping"): assembly at most 3 products; the step time
grows at most 1.5x faster than the particle count from 10^3 to 10^5; at least
5x faster than the straightforward step at 10^4 and 10^5.

Usage: python benchmarks/cloth_scaling.py [--widths 32 100 316] [--steps 3] [--rtol 1e-5] [--out FILE]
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
from integrator.compiled import kernels  # noqa: E402
from integrator.stepping.compiled import scene_arrays  # noqa: E402
from integrator.linalg.policies import CG_MAX_ITERATIONS, AutoSolver  # noqa: E402
from integrator.stepping.plan import Kernel  # noqa: E402
from integrator.model.builders import cloth  # noqa: E402

H = 1 / 60
SCIPY_DEFAULT_RTOL = 1e-5  # scipy.sparse.linalg.cg's own default
LIBRARY_RTOL = AutoSolver().rtol  # the FMU's policy


def timed(function):
    start = time.perf_counter()
    value = function()
    return time.perf_counter() - start, value


def straightforward_step(system, state, drag):
    """The baseline: COO -> CSR every step, sparse arithmetic, Jacobi-CG from zero at scipy's default tolerance."""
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
    x, info = spla.cg(A, b, rtol=SCIPY_DEFAULT_RTOL, maxiter=CG_MAX_ITERATIONS, M=sp.diags(1.0 / A.diagonal()))
    dv = np.zeros(system.ndof)
    dv[free] = x
    v = state.v + dv
    return lib.SecondOrderState(state.x + H * v, v)


def assembly_and_product(system, state, drag):
    """Seconds of the compiled assembly (forces, blocks, CSR values) and of one scipy product of that matrix."""
    scene, layout = scene_arrays(system, Kernel.CG, AutoSolver(), definite=True)
    k = kernels()
    n = system.ndof
    springs = scene.pairs.shape[0]
    f, K, D = np.empty(n), np.empty((springs, 3, 3)), np.empty((springs, 3, 3))
    storage = np.empty(layout.size)

    def assemble():
        k.add_forces(state.x, state.v, drag, scene, f)
        k.spring_blocks(state.x, state.v, scene, K, D)
        k.assemble(K, D, H, scene, layout, storage)

    assemble()
    pattern = system.pattern
    matrix = sp.csr_matrix((storage[:layout.values], pattern.free_indices, pattern.free_indptr),
                           shape=(pattern.n_free, pattern.n_free))
    vector = np.ones(pattern.n_free)
    product = min(timed(lambda: matrix @ vector)[0] for _ in range(7))
    assembly = statistics.median(timed(assemble)[0] for _ in range(5))
    return assembly, product


def measure(width: int, steps: int, rtol: float) -> dict:
    setup = cloth(width)
    system = lib.MassSpringSystem(setup.scene)  # the plan gives large cloth CG and the definite Jacobian
    drag = np.array([0.0, 0.0, 0.5])
    dynamics = system.bind(drag)
    method = lib.LinearizedImplicitEuler()
    row = dict(width=width, particles=width * width, unknowns=int(system.free_dofs.size))
    for label, tolerance in (("equal", rtol), ("default", LIBRARY_RTOL)):
        solver = AutoSolver(rtol=tolerance)
        state = system.initial_state(setup.positions)
        # (no work limit: the first step from flat takes thousands of CG iterations at 10^5 particles, more
        # than the FMU's default `max_work` pays for; this times the steps, the limit is another question)
        state = lib.advance(dynamics, state, method, H, H, solver=solver, max_work=math.inf).state  # warm-up
        times, iterations = [], []
        for _ in range(steps):
            seconds, result = timed(lambda: lib.advance(dynamics, state, method, H, H, solver=solver,
                                                        max_work=math.inf))
            times.append(seconds)
            iterations.append(result.linear_iterations)
            state = result.state
        row[f"step_seconds_{label}"] = statistics.median(times)
        row[f"cg_iterations_{label}"] = int(statistics.median(iterations))
        row[f"path_{label}"] = result.path
        row[f"rtol_{label}"] = tolerance
        if label == "equal":
            row["assembly_seconds"], row["spmv_seconds"] = assembly_and_product(system, state, drag)
    baseline = system.initial_state(setup.positions)
    baseline = straightforward_step(system, baseline, drag)
    row["baseline_step_seconds"] = statistics.median(
        timed(lambda: straightforward_step(system, baseline, drag))[0] for _ in range(steps))
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[32, 100, 316])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--rtol", type=float, default=SCIPY_DEFAULT_RTOL, help="our CG tolerance in the 'equal' run")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_cloth.json")
    args = parser.parse_args(argv)

    rows = [measure(w, args.steps, args.rtol) for w in args.widths]
    for previous, row in zip(rows, rows[1:]):
        growth = row["step_seconds_equal"] / previous["step_seconds_equal"]
        row["growth_vs_particle_ratio"] = growth / (row["particles"] / previous["particles"])
    if len(rows) >= 2:
        first, last = rows[0], rows[-1]
        growth = last["step_seconds_equal"] / first["step_seconds_equal"]
        last["growth_vs_particle_ratio_overall"] = growth / (last["particles"] / first["particles"])
    result = {"machine": machine(), "h": H, "baseline_rtol": SCIPY_DEFAULT_RTOL, "rows": rows}
    write_json(args.out, result)
    print(f"machine: {result['machine']}; implicit Euler, h = 1/60; baseline: COO + Jacobi-CG at rtol "
          f"{SCIPY_DEFAULT_RTOL:g}; ours at rtol {args.rtol:g} (equal) and {LIBRARY_RTOL:g} (the library's default)")
    header = (f"{'particles':>9} {'path (equal)':>16} {'step [ms]':>10} {'CG its':>7} {'assembly/spmv':>14} "
              f"{'baseline/ours':>14} {'growth/particles':>17} | {'default rtol: path':>22} {'step [ms]':>10} "
              f"{'CG its':>7} {'baseline/ours':>14}")
    print(header)
    for row in rows:
        growth = row.get("growth_vs_particle_ratio")
        print(f"{row['particles']:>9} {row['path_equal']:>16} {row['step_seconds_equal'] * 1e3:>10.1f} "
              f"{row['cg_iterations_equal']:>7} {row['assembly_seconds'] / row['spmv_seconds']:>14.1f} "
              f"{row['baseline_step_seconds'] / row['step_seconds_equal']:>14.2f} "
              f"{'' if growth is None else format(growth, '.2f'):>17} | {row['path_default']:>22} "
              f"{row['step_seconds_default'] * 1e3:>10.1f} {row['cg_iterations_default']:>7} "
              f"{row['baseline_step_seconds'] / row['step_seconds_default']:>14.2f}")
    if len(rows) >= 2:
        print(f"growth of the step time / growth of the particle count, first to last: "
              f"{rows[-1]['growth_vs_particle_ratio_overall']:.2f}")
    print("goals: assembly/spmv <= 3, baseline/ours >= 5 (10^4, 10^5), growth/particles <= 1.5")
    print(f"written to {args.out}")
    return 0 if all(math.isfinite(r["step_seconds_equal"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

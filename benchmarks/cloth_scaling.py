"""Cloth at 10^3, 10^4, 10^5 particles: implicit Euler at h = 1/60, ratios measured in one process.

For each cloth:W (W^2 particles, the falling cloth dragged at a corner) it
takes ``--steps`` steps from flat after a warm-up step (imports, compilation,
the multigrid's set-up), timing

* this library's step as the MassSpring FMU takes it (the planner's path,
  the definite spring Jacobian, CG's memory of the last solves carried from
  step to step as the FMU carries it), at the library's default policy
  (``AutoSolver``, rtol 1e-10) and at the baseline's tolerance (``--rtol``,
  default 1e-5, scipy's own);
* a straightforward vectorized scipy step of the same mathematics (the same
  force kernels and the same definite Jacobian): COO triplets converted to CSR
  every step, the system matrix by sparse arithmetic, Jacobi-preconditioned CG
  from zero at scipy's default tolerance (rtol 1e-5). It is timed from the
  same states as ours (our default run's), so both solve the same systems. (Its
  full Jacobian, which is indefinite where springs are compressed, made CG stop
  at its iteration cap and the cloth fall 200 m in six steps.) Nothing checks
  it: it returns the steps our guard redoes in halves (``rejected_steps``);

and, inside the step, its assembly of ``M - h df/dv - h^2 df/dx`` on the path
the plan took, in units of one sparse matrix-vector product of that matrix
(scipy's, CSR): on the compiled CG interval the kernels' forces, spring
Jacobian blocks and free-dof CSR values; on the multigrid's path the compiled
evaluation (forces, Jacobian values on the full pattern) and the free dofs'
BSR matrix. The accuracy: the handle after
the warm-up and the timed steps, of ours (default) and of the straightforward
step's own run, against a tight reference (implicit Euler in 16 substeps per
step, our default policy) up to ``--reference-up-to`` particles.

Goals (issue 24): assembly at most 3 products; the step time grows at most 1.3x
faster than the particle count from 10^3 to 10^5; at least 5x faster than the
straightforward step at 10^4 and 10^5 with the handle as close to the reference; at k = 1e6
(``--stiffness 1e6``), at least 10x. The baseline's CG stops at ``CG_MAX_ITERATIONS``: where it does
(its iterations read 2000), its step is not solved, and its handle's error says so.

Usage: python benchmarks/cloth_scaling.py [--widths 32 100 316] [--steps 3] [--rtol 1e-5]
       [--reference-up-to 10000] [--stiffness 1e3] [--out FILE]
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
from integrator.model.builders import DEFAULT_STIFFNESS, cloth  # noqa: E402

H = 1 / 60
SCIPY_DEFAULT_RTOL = 1e-5  # scipy.sparse.linalg.cg's own default
LIBRARY_RTOL = AutoSolver().rtol  # the FMU's policy


def timed(function):
    start = time.perf_counter()
    value = function()
    return time.perf_counter() - start, value


def straightforward_step(system, state, drag):
    """The baseline: COO -> CSR every step, sparse arithmetic, Jacobi-CG from zero at scipy's default tolerance.

    Returns ``(state, CG iterations)``."""
    terms = system.force_terms(state.x, state.v, drag, definite=True)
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
    iterations = 0

    def count(_x):
        nonlocal iterations
        iterations += 1

    x, info = spla.cg(A, b, rtol=SCIPY_DEFAULT_RTOL, maxiter=CG_MAX_ITERATIONS, M=sp.diags(1.0 / A.diagonal()),
                      callback=count)
    dv = np.zeros(system.ndof)
    dv[free] = x
    v = state.v + dv
    return lib.SecondOrderState(state.x + H * v, v), iterations


def assembly_and_product(system, state, drag, path: str):
    """Seconds of the assembly the plan's ``path`` makes and of one scipy product of that matrix (CSR).

    The multigrid's path (``cg_amg...``, numpy's CG): the compiled evaluation (forces and the springs'
    Jacobian values on the full pattern) and the free dofs' BSR matrix from it. The compiled CG
    interval's: forces, spring blocks and the free-dof CSR values in one kernel call each."""
    if path.startswith("cg_amg"):
        dynamics = system.bind(drag, definite_jacobian=True, compiled_assembly=True)

        def assemble_blocks():
            return dynamics.free_system_matrix(dynamics.evaluate(state.x, state.v), H, blocked=True)

        matrix = sp.csr_matrix(assemble_blocks())
        vector = np.ones(matrix.shape[0])
        product = min(timed(lambda: matrix @ vector)[0] for _ in range(7))
        return statistics.median(timed(assemble_blocks)[0] for _ in range(5)), product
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


def our_run(system, dynamics, initial, steps: int, tolerance: float):
    """Our warm-up step and ``steps`` timed ones from ``initial``, as the FMU takes them: the states (the
    warm-up's end first), seconds, CG iterations and steps redone per timed step, and the last path."""
    method, solver = lib.LinearizedImplicitEuler(), AutoSolver(rtol=tolerance)
    state, memory = initial, None
    states, seconds, iterations, redone = [], [], [], []
    for step in range(steps + 1):
        # (no work limit: the first step from flat takes thousands of CG iterations at 10^5 particles, more
        # than the FMU's default `max_work` pays for; this times the steps, the limit is another question)
        elapsed, result = timed(lambda: lib.advance(dynamics, state, method, H, H, solver=solver, max_work=math.inf,
                                                    solve_memory=memory))
        state, memory = result.state, result.solve_memory
        states.append(state)
        if step:
            seconds.append(elapsed)
            iterations.append(result.linear_iterations)
            redone.append(result.rejected_steps)
    return states, seconds, iterations, redone, result.path


def reference_run(dynamics, initial, steps: int):
    """The tight reference: implicit Euler in 16 substeps per step (its error about 1/16 of one step's)."""
    state = initial
    for _ in range(steps + 1):
        state = lib.advance(dynamics, state, lib.LinearizedImplicitEuler(), H, H / 16, solver=AutoSolver(),
                            max_work=math.inf).state
    return state


def measure(width: int, steps: int, rtol: float, reference_up_to: int, stiffness: float) -> dict:
    setup = cloth(width, stiffness=stiffness)
    system = lib.MassSpringSystem(setup.scene)  # the plan gives large cloth CG and the definite Jacobian
    drag = np.array([0.0, 0.0, 0.5])
    dynamics = system.bind(drag)
    handle = 3 * setup.scene.handle + np.arange(3)
    initial = system.initial_state(setup.positions)
    row = dict(width=width, particles=width * width, unknowns=int(system.free_dofs.size), stiffness=stiffness)
    for label, tolerance in (("default", LIBRARY_RTOL), ("equal", rtol)):
        states, seconds, iterations, redone, path = our_run(system, dynamics, initial, steps, tolerance)
        row[f"step_seconds_{label}"] = statistics.median(seconds)
        row[f"cg_iterations_{label}"] = int(statistics.median(iterations))
        row[f"redone_{label}"] = int(sum(redone))
        row[f"path_{label}"] = path
        row[f"rtol_{label}"] = tolerance
        row[f"handle_{label}"] = states[-1].x[handle].tolist()
        if label == "default":
            trajectory = states
    row["assembly_seconds"], row["spmv_seconds"] = assembly_and_product(system, trajectory[-1], drag,
                                                                         row["path_default"])
    # the baseline from the very states our default run's timed steps started from
    baseline = [timed(lambda: straightforward_step(system, start, drag)) for start in trajectory[:-1]]
    row["baseline_step_seconds"] = statistics.median(seconds for seconds, _ in baseline)
    row["baseline_cg_iterations"] = int(statistics.median(iterations for _, (_, iterations) in baseline))
    own = initial
    for _ in range(steps + 1):
        own, _ = straightforward_step(system, own, drag)
    row["handle_baseline"] = own.x[handle].tolist()
    if row["particles"] <= reference_up_to:
        reference = reference_run(dynamics, initial, steps).x[handle]
        row["handle_error_ours"] = float(np.linalg.norm(np.array(row["handle_default"]) - reference))
        row["handle_error_baseline"] = float(np.linalg.norm(own.x[handle] - reference))
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[32, 100, 316])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--rtol", type=float, default=SCIPY_DEFAULT_RTOL, help="our CG tolerance in the 'equal' run")
    parser.add_argument("--reference-up-to", type=int, default=10_000,
                        help="particles up to which the handle is compared with a tight reference (16x the steps)")
    parser.add_argument("--stiffness", type=float, default=DEFAULT_STIFFNESS,
                        help="every spring's k, N/m (the cloth's default; issue 24 asks for 1e3 and 1e6)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_cloth.json")
    args = parser.parse_args(argv)

    rows = [measure(w, args.steps, args.rtol, args.reference_up_to, args.stiffness) for w in args.widths]
    for previous, row in zip(rows, rows[1:]):
        growth = row["step_seconds_default"] / previous["step_seconds_default"]
        row["growth_vs_particle_ratio"] = growth / (row["particles"] / previous["particles"])
    if len(rows) >= 2:
        first, last = rows[0], rows[-1]
        growth = last["step_seconds_default"] / first["step_seconds_default"]
        last["growth_vs_particle_ratio_overall"] = growth / (last["particles"] / first["particles"])
    result = {"machine": machine(), "h": H, "baseline_rtol": SCIPY_DEFAULT_RTOL, "rows": rows}
    write_json(args.out, result)
    print(f"machine: {result['machine']}; cloth k = {args.stiffness:g} N/m; implicit Euler, h = 1/60, {args.steps} "
          f"steps after one from flat; baseline: "
          f"COO + Jacobi-CG at rtol {SCIPY_DEFAULT_RTOL:g} from our default run's states; ours at the library's "
          f"default rtol {LIBRARY_RTOL:g} and at rtol {args.rtol:g} (equal)")
    print(f"{'particles':>9} | {'default: path':>14} {'step [ms]':>10} {'CG its':>6} {'redone':>6} | "
          f"{'equal: path':>12} {'step [ms]':>10} {'CG its':>6} | {'baseline [ms]':>13} {'CG its':>6} | "
          f"{'baseline/ours: default':>22} {'equal':>6} | {'handle error: ours':>18} {'baseline':>9} | "
          f"{'assembly/spmv':>13} {'growth/particles':>16}")
    for row in rows:
        growth = row.get("growth_vs_particle_ratio")
        errors = (f"{row['handle_error_ours']:>18.2e} {row['handle_error_baseline']:>9.2e}"
                  if "handle_error_ours" in row else f"{'(no reference)':>28}")
        print(f"{row['particles']:>9} | {row['path_default']:>14} {row['step_seconds_default'] * 1e3:>10.1f} "
              f"{row['cg_iterations_default']:>6} {row['redone_default']:>6} | {row['path_equal']:>12} "
              f"{row['step_seconds_equal'] * 1e3:>10.1f} {row['cg_iterations_equal']:>6} | "
              f"{row['baseline_step_seconds'] * 1e3:>13.1f} {row['baseline_cg_iterations']:>6} | "
              f"{row['baseline_step_seconds'] / row['step_seconds_default']:>22.2f} "
              f"{row['baseline_step_seconds'] / row['step_seconds_equal']:>6.2f} | {errors} | "
              f"{row['assembly_seconds'] / row['spmv_seconds']:>13.1f} "
              f"{'' if growth is None else format(growth, '.2f'):>16}")
    if len(rows) >= 2:
        print(f"growth of the step time (default) / growth of the particle count, first to last: "
              f"{rows[-1]['growth_vs_particle_ratio_overall']:.2f}")
    print("goals: assembly/spmv <= 3, baseline/ours >= 5 (10^4, 10^5) with the handle as close to the reference, "
          "growth/particles <= 1.3")
    print(f"written to {args.out}")
    return 0 if all(math.isfinite(r["step_seconds_equal"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""Work-precision: run time against error for every stepper of ours and scipy's Radau, BDF and LSODA.

Scenes: decay ``x' = -k x``, the particle-on-line in first-order form and as a
mass on the penalty line (second order), with a constant dragging force,
``chain:50`` and a small cloth. Errors against a reference: the analytic
solution where there is one, otherwise scipy Radau at rtol = atol = 1e-12,
itself checked against DOP853 at 1e-12 (the discrepancy is in the JSON).
Two errors per run: at the final time, and the maximum over the output grid
(the table uses the latter). First-order scenes measure the whole state,
second-order ones the positions.

Contestants, all on the same right-hand side and Jacobian:

* ours, at a sweep of fixed steps ``h = T / n``: every method through
  :func:`integrator.advance`, which takes the closed-form path where the scene
  is decoupled and linear (decay, particle), as the FMUs do; on those scenes
  also ``<method>/stepwise``, forced substep by substep;
* ours, adaptive (``implicit_euler`` and ``sdirk2`` at a sweep of tolerances);
* scipy ``solve_ivp`` with Radau, BDF (analytic sparse Jacobian) and LSODA
  (analytic Jacobian, dense: LSODA takes no sparse one) at a sweep of
  tolerances, ``rtol = atol``.

Timing: single-threaded BLAS (set before numpy loads), one warm-up run, then
the median of ``--repeats`` runs, all in one process; a sweep stops once a
run exceeds ``--budget`` seconds or the error is below 1e-10.

Output: ``out/work_precision.json`` (every point), ``out/work_precision.png``
(log-log error against time, one panel per scene) and a printed table of
the time each contestant needs to reach errors 1e-2, 1e-4, 1e-6 (log-log
interpolation between its points), with the ratio best scipy / ours.

Goals (issue 5): on the stiff particle (k = 1e6) and ``chain:50`` our best
method reaches each error level at least 3x faster than the best of
Radau/BDF/LSODA; stepwise implicit Euler reaches 1e-3 at least 100x faster
than stepwise explicit Euler on the stiff particle.

Usage: python benchmarks/work_precision.py [--quick] [--repeats 3] [--budget 1.0] [--out-dir out]
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # single-threaded BLAS: must precede the numpy import

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import integrator as lib  # noqa: E402
from benchmarks.common import machine, write_json  # noqa: E402
from integrator.planner import AutoSolver  # noqa: E402

LEVELS = (1e-2, 1e-4, 1e-6)
SCIPY_METHODS = ("Radau", "BDF", "LSODA")
ADAPTIVE = lib.ADAPTIVE_METHODS
SMALLEST_ERROR = 1e-10
ERROR_FLOOR = 1e-12  # the plot's lowest error


@dataclass
class Problem:
    """A scene as a first-order ODE for scipy and as dynamics + state for us."""

    name: str
    dynamics: object
    state: object
    t_end: float
    outputs: int
    closed_form: bool           # whether advance() has a closed-form path here
    exact: Callable | None = None
    reference: np.ndarray | None = None   # errors are measured against this, shape (outputs + 1, m)
    reference_check: float | None = None  # |Radau - DOP853| when the reference is numerical
    ndof: int = 0
    points: list = field(default_factory=list)
    table: list = field(default_factory=list)

    @property
    def second_order(self) -> bool:
        return self.dynamics.order == 2

    @property
    def grid(self) -> np.ndarray:
        return np.linspace(0.0, self.t_end, self.outputs + 1)

    def flat(self, state) -> np.ndarray:
        return state if isinstance(state, np.ndarray) else np.concatenate([state.x, state.v])

    def measured(self, flat: np.ndarray) -> np.ndarray:
        """What the error is measured on: the state (first order) or the positions (second order)."""
        return flat[..., :self.ndof] if self.second_order else flat

    def rhs(self, t, y):
        if not self.second_order:
            return self.dynamics.rhs(y)
        return self.dynamics.first_order_rhs(t, y)

    def jacobian(self, t, y):
        if not self.second_order:
            return sp.csc_matrix(self.dynamics.jacobian(y))
        return self.dynamics.first_order_jacobian(t, y)


def first_order(name, dynamics, X0, t_end, outputs):
    return Problem(name, dynamics, np.asarray(X0, dtype=float), t_end, outputs, True,
                   exact=lambda t: dynamics.exact(np.asarray(X0, dtype=float), t))


def particle_second_order(k, *, t_end, outputs, m=1.0, c=None, y0=0.1, fx=1.0, fy=10.0):
    """m p'' = f + [0, -k y] - c v with a damping ratio 0.1 by default; exact solution per axis."""
    c = 0.2 * math.sqrt(k * m) if c is None else c
    system = lib.MassSpringSystem(lib.particle_on_line_scene(k=k, m=m, c=c))
    state = lib.SecondOrderState(np.array([0.0, y0]), np.array([0.0, 0.0]))

    def exact(t):
        # x: m x'' = fx - c x', x(0) = x'(0) = 0
        x = fx / c * (t - m / c * (1.0 - math.exp(-c / m * t)))
        # y: damped oscillator about y* = fy / k
        w0, zeta = math.sqrt(k / m), c / (2.0 * math.sqrt(k * m))
        wd = w0 * math.sqrt(1.0 - zeta * zeta)
        a = y0 - fy / k
        y = fy / k + math.exp(-zeta * w0 * t) * a * (math.cos(wd * t) + zeta * w0 / wd * math.sin(wd * t))
        return np.array([x, y])

    problem = Problem(f"particle, 2nd order, k={k:g}", system.bind((fx, fy)), state, t_end, outputs, True, ndof=2)
    problem.exact = lambda t: np.concatenate([exact(t), [0.0, 0.0]])
    return problem


def scene_problem(spec, *, t_end, outputs, drag=(1.0, 0.0, 0.0)):
    setup = lib.load_scene(spec)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions, setup.velocities)
    return Problem(spec, system.bind(np.array(drag)), state, t_end, outputs, False, ndof=state.x.size)


def problems(quick: bool) -> list[Problem]:
    if quick:
        return [first_order("decay, k=1e4", lib.Decay(1e4), [1.0], 1.0, 10),
                first_order(f"particle, 1st order, k={1e6:g}", lib.ParticleOnLineFirstOrder(1e6, 1.0, 10.0), [0.0, 0.1], 1.0, 10),
                particle_second_order(1e6, t_end=0.05, outputs=10),
                scene_problem("chain:10", t_end=0.1, outputs=10)]
    found = [first_order(f"decay, k={k:g}", lib.Decay(k), [1.0], 1.0, 20) for k in (1.0, 1e4, 1e8)]
    found += [first_order(f"particle, 1st order, k={k:g}", lib.ParticleOnLineFirstOrder(k, 1.0, 10.0), [0.0, 0.1], 1.0, 20)
              for k in (1e2, 1e4, 1e6, 1e8)]
    # second order: resolve a window of the damped oscillation (about 8 of its periods)
    found += [particle_second_order(k, t_end=min(1.0, 50.0 / math.sqrt(k)), outputs=20) for k in (1e2, 1e4, 1e6, 1e8)]
    found += [scene_problem("chain:50", t_end=0.5, outputs=20), scene_problem("cloth:6", t_end=0.5, outputs=20)]
    return found


def set_reference(problem: Problem) -> None:
    grid = problem.grid
    if problem.exact is not None:
        problem.reference = problem.measured(np.array([problem.exact(t) for t in grid]))
        return
    y0 = problem.flat(problem.state)
    radau = solve_ivp(problem.rhs, (0.0, problem.t_end), y0, method="Radau", t_eval=grid, rtol=1e-12, atol=1e-12,
                      jac=problem.jacobian)
    dop = solve_ivp(problem.rhs, (0.0, problem.t_end), y0, method="DOP853", t_eval=grid, rtol=1e-12, atol=1e-12)
    if not (radau.success and dop.success):
        raise RuntimeError(f"{problem.name}: reference failed: {radau.message} / {dop.message}")
    problem.reference = problem.measured(radau.y.T)
    problem.reference_check = float(np.max(np.abs(problem.measured(radau.y.T) - problem.measured(dop.y.T))))


def errors_of(problem: Problem, trajectory: np.ndarray) -> tuple[float, float]:
    difference = np.abs(problem.measured(trajectory) - problem.reference)
    if not np.all(np.isfinite(difference)):
        return math.inf, math.inf
    return float(np.max(difference[-1])), float(np.max(difference))


def ours(problem: Problem, method: str, h: float, tolerance: float, closed_form: bool) -> np.ndarray:
    solver = AutoSolver() if problem.second_order else None
    scheme = lib.make_method(method)
    grid = problem.grid
    state, proposal = problem.state, lib.StepProposal()
    trajectory = [problem.flat(state)]
    for start, end in zip(grid[:-1], grid[1:]):
        result = lib.advance(problem.dynamics, state, scheme, end - start, h, stepwise=not closed_form, solver=solver,
                             tolerance=tolerance, proposal=proposal)
        state, proposal = result.state, result.proposal
        trajectory.append(problem.flat(state))
    return np.array(trajectory)


def scipy_run(problem: Problem, method: str, tolerance: float) -> np.ndarray:
    if method == "LSODA":  # LSODA takes dense Jacobians only
        jacobian = lambda t, y: problem.jacobian(t, y).toarray()  # noqa: E731
    else:
        jacobian = problem.jacobian
    solution = solve_ivp(problem.rhs, (0.0, problem.t_end), problem.flat(problem.state), method=method,
                         t_eval=problem.grid, rtol=tolerance, atol=tolerance, jac=jacobian)
    if not solution.success or solution.y.shape[1] != problem.grid.size:
        raise lib.StepFailure(f"scipy {method}: {solution.message}")
    return solution.y.T


def timed_median(run, repeats: int) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    result = run()  # warm-up (caches, first-call costs); also the result
    first = time.perf_counter() - start
    times = [first]
    if repeats > 1:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            run()
            times.append(time.perf_counter() - start)
    return statistics.median(times), result


def sweep(problem: Problem, contestant: str, family: str, settings, run, repeats: int, budget: float) -> None:
    """Run ``run(setting)`` over ``settings`` (coarse to fine) until over budget or below SMALLEST_ERROR."""
    for setting in settings:
        try:
            with np.errstate(all="ignore"):
                seconds, trajectory = timed_median(lambda: run(setting), repeats)
            final, maximum = errors_of(problem, trajectory)
        except (lib.StepFailure, ValueError, np.linalg.LinAlgError) as failure:
            problem.points.append(dict(contestant=contestant, family=family, setting=setting, failed=str(failure)[:200]))
            continue
        problem.points.append(dict(contestant=contestant, family=family, setting=setting, seconds=seconds,
                                   final_error=final, max_error=maximum))
        if seconds > budget or maximum < SMALLEST_ERROR:
            break


def measure(problem: Problem, repeats: int, budget: float, quick: bool) -> None:
    set_reference(problem)
    methods = [m for m in lib.METHODS if problem.second_order or m != "symplectic_euler"]
    counts = [int(round(10 ** e)) for e in np.arange(1.0, 6.01 if not quick else 4.01, 0.5)]
    steps = [problem.t_end / n for n in counts]
    tolerances = [10.0 ** -e for e in range(2, 11 if not quick else 8)]
    for method in methods:
        sweep(problem, method, "ours", steps, lambda h, m=method: ours(problem, m, h, 0.0, True), repeats, budget)
        if problem.closed_form:
            sweep(problem, f"{method}/stepwise", "ours", steps,
                  lambda h, m=method: ours(problem, m, h, 0.0, False), repeats, budget)
    for method in ADAPTIVE:
        sweep(problem, f"{method}/adaptive", "ours", tolerances,
              lambda tol, m=method: ours(problem, m, 0.0, tol, False), repeats, budget)
    for method in SCIPY_METHODS:
        sweep(problem, f"scipy {method}", "scipy", tolerances, lambda tol, m=method: scipy_run(problem, m, tol),
              repeats, budget)


def time_to_reach(points, level: float) -> float | None:
    """Interpolated run time at which the maximum error reaches ``level`` (None if it never does)."""
    good = sorted(((p["max_error"], p["seconds"]) for p in points if "seconds" in p and math.isfinite(p["max_error"])),
                  key=lambda e: -e[0])
    reached = [(e, s) for e, s in good if e <= level]
    if not reached:
        return None
    fastest_reaching = min(s for e, s in reached)
    above = [(e, s) for e, s in good if e > level]
    if not above:
        return fastest_reaching
    # interpolate between the cheapest point above and the cheapest point at or below the level
    e_hi, s_hi = min(above, key=lambda p: p[1])
    e_lo, s_lo = min(reached, key=lambda p: p[1])
    if e_lo <= 0 or s_lo <= s_hi:
        return fastest_reaching
    fraction = (math.log(e_hi) - math.log(level)) / (math.log(e_hi) - math.log(max(e_lo, 1e-300)))
    return min(fastest_reaching, math.exp(math.log(s_hi) + fraction * (math.log(s_lo) - math.log(s_hi))))


def table(problem: Problem) -> list[dict]:
    contestants = list(dict.fromkeys(p["contestant"] for p in problem.points))
    rows = []
    for contestant in contestants:
        points = [p for p in problem.points if p["contestant"] == contestant]
        rows.append(dict(contestant=contestant, family=points[0]["family"],
                         times={f"{level:g}": time_to_reach(points, level) for level in LEVELS}))
    for level in LEVELS:
        key = f"{level:g}"
        scipy_best = min((r["times"][key] for r in rows if r["family"] == "scipy" and r["times"][key]), default=None)
        for row in rows:
            t = row["times"][key]
            row.setdefault("speedup_vs_best_scipy", {})[key] = (scipy_best / t) if (scipy_best and t) else None
    return rows


def is_goal_scene(name: str) -> bool:
    """The stiff particle (k = 1e6, both forms) and the chain (chain:50; chain:10 in --quick)."""
    return (name.startswith("particle") and name.endswith("k=1e+06")) or name.startswith("chain")


def summary(problems_: list[Problem]) -> list[dict]:
    """The issue's goals, measured."""
    goals = []
    for problem in problems_:
        if not is_goal_scene(problem.name):
            continue
        rows = problem.table
        for level in LEVELS:
            key = f"{level:g}"
            ours_rows = [r for r in rows if r["family"] == "ours" and r["times"][key]]
            best = min(ours_rows, key=lambda r: r["times"][key], default=None)
            speedup = best["speedup_vs_best_scipy"][key] if best else None
            goals.append(dict(scene=problem.name, goal=f"best of ours >= 3x faster than best scipy at {key}",
                              best=best["contestant"] if best else None, ratio=speedup,
                              met=bool(speedup is not None and speedup >= 3.0)))
    for problem in problems_:
        if problem.name.startswith("particle, 1st order") and "1e+06" in problem.name:
            points = {c: [p for p in problem.points if p["contestant"] == c]
                      for c in ("implicit_euler/stepwise", "explicit_euler/stepwise")}
            implicit, explicit = (time_to_reach(points[c], 1e-3) for c in points)
            ratio = explicit / implicit if implicit and explicit else None
            goals.append(dict(scene=problem.name, goal="stepwise implicit Euler >= 100x faster than explicit at 1e-3",
                              ratio=ratio, met=bool(ratio is not None and ratio >= 100), best="implicit_euler/stepwise"))
    return goals


def plot(problems_: list[Problem], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(4, len(problems_))
    rows = math.ceil(len(problems_) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4.4 * columns, 3.6 * rows + 1.0), squeeze=False)
    everyone = list(dict.fromkeys(p["contestant"] for problem in problems_ for p in problem.points))
    colours = {name: plt.get_cmap("tab20")(i % 20) for i, name in enumerate(everyone)}
    for axis, problem in zip(axes.flat, problems_):
        contestants = list(dict.fromkeys(p["contestant"] for p in problem.points))
        for contestant in contestants:
            # errors below 1e-12 are round-off (exact discrete solutions): drawn at the floor
            pts = sorted((p["seconds"], max(p["max_error"], ERROR_FLOOR)) for p in problem.points
                         if p["contestant"] == contestant and "seconds" in p and p["max_error"] < 1e3)
            if not pts:
                continue
            style = "--" if contestant.startswith("scipy") else ("-." if "/stepwise" in contestant else "-")
            axis.loglog([s for s, _ in pts], [e for _, e in pts], style, marker=".", label=contestant, linewidth=1,
                        color=colours[contestant])
        axis.set_ylim(ERROR_FLOOR / 3, 1e2)
        axis.set_title(problem.name, fontsize=9)
        axis.set_xlabel("run time [s]", fontsize=8)
        axis.set_ylabel("max error over the grid", fontsize=8)
        axis.tick_params(labelsize=7)
        axis.grid(True, which="major", alpha=0.3)
    for axis in list(axes.flat)[len(problems_):]:
        axis.axis("off")
    handles = {}
    for axis in axes.flat:
        for handle, label in zip(*axis.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    figure.legend(list(handles.values()), list(handles.keys()), loc="lower center", ncol=6, fontsize=7)
    figure.tight_layout(rect=(0, 0.08, 1, 1))
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a short but real run (4 small scenes, coarse sweeps)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--budget", type=float, default=1.0, help="stop a sweep after a run longer than this, s")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "out")
    parser.add_argument("--replot", type=Path, default=None, help="only redraw the PNG from this JSON")
    args = parser.parse_args(argv)
    if args.replot is not None:
        from types import SimpleNamespace

        saved = json.loads(args.replot.read_text())
        plot([SimpleNamespace(name=s["name"], points=s["points"]) for s in saved["scenes"]],
             args.out_dir / "work_precision.png")
        return 0
    found = problems(args.quick)
    for problem in found:
        started = time.perf_counter()
        measure(problem, args.repeats, args.budget, args.quick)
        problem.table = table(problem)
        print(f"[{problem.name}: {len(problem.points)} runs in {time.perf_counter() - started:.1f} s]", file=sys.stderr)
    goals = summary(found)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine(), "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"), "repeats": args.repeats,
              "levels": list(LEVELS), "goals": goals,
              "scenes": [dict(name=p.name, t_end=p.t_end, outputs=p.outputs,
                              reference="analytic" if p.exact is not None else "scipy Radau rtol=atol=1e-12",
                              reference_vs_dop853=p.reference_check, table=p.table, points=p.points) for p in found]}
    write_json(args.out_dir / "work_precision.json", result)
    plot(found, args.out_dir / "work_precision.png")

    print(f"machine: {result['machine']}, single-threaded BLAS; time [ms] to reach max error over the output grid")
    for problem in found:
        note = "" if problem.reference_check is None else f" (reference: Radau 1e-12, |Radau - DOP853| = {problem.reference_check:.1e})"
        print(f"\n## {problem.name}, t_end = {problem.t_end:g} s{note}")
        print(f"{'contestant':<30}" + "".join(f"{'@' + format(level, 'g'):>11}{'best scipy/x':>13}" for level in LEVELS))
        for row in problem.table:
            cells = ""
            for level in LEVELS:
                key = f"{level:g}"
                t, s = row["times"][key], row["speedup_vs_best_scipy"][key]
                cells += f"{'-' if t is None else format(t * 1e3, '.3g'):>11}{'-' if s is None else format(s, '.3g'):>13}"
            print(f"{row['contestant']:<30}{cells}")
    print("\n## goals")
    for goal in goals:
        ratio = "-" if goal["ratio"] is None else f"{goal['ratio']:.3g}"
        print(f"{goal['scene']:<32} {goal['goal']:<60} {goal['best'] or '-':<26} ratio {ratio:>8}  "
              f"{'met' if goal['met'] else 'NOT met'}")
    print(f"\nwritten: {args.out_dir / 'work_precision.json'}, {args.out_dir / 'work_precision.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

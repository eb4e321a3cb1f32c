"""What a unit of the work limit costs, path by path: ``python benchmarks/work_units.py [--quick]``.

The FMUs' ``max_work`` counts work, not time (integrator/stepping/execute.py,
:func:`~integrator.stepping.execute.charged_work`): substeps priced by their unknowns,
the path and the method's solves per step, and conjugate-gradient iterations priced by
the matrix's nonzeros. This times one communication step of each scene, path and method
and prints the microseconds per unit, so that a price far from the others shows (the
default ``max_work`` = 1e7 is meant to be about half a minute everywhere). Each row is
the median of ``--repeats`` steps continuing from the one before; the intervals are long
enough (100 substeps and more, or a large scene) that the price of their substeps shows, not
the few tens of microseconds a communication step costs besides.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import integrator as lib  # noqa: E402
from integrator.model.builders import chain, cloth, with_spring_stiffness  # noqa: E402
from integrator.stepping.execute import DEFAULT_MAX_WORK, charged_work  # noqa: E402

from benchmarks.common import machine, write_json  # noqa: E402

#: (scene, builder, method, interval, step, compiled[, tolerance])
CASES = [
    ("chain:10", lambda: chain(10), "implicit_euler", 1.0, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "implicit_euler", 0.01, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "rosenbrock", 0.01, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "sdirk2", 0.01, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "trapezoidal", 0.01, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "bdf2", 0.01, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "extrapolated_euler", 0.01, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "esdirk4", 0.01, 1e-3, None),
    ("chain:1000", lambda: with_spring_stiffness(chain(1000), 1e5), "implicit_euler_newton", 0.01, 1e-3, None),
    ("cloth:10", lambda: cloth(10), "implicit_euler", 0.1, 1e-3, False),
    ("cloth:20", lambda: cloth(20), "implicit_euler", 0.01, 1e-3, False),
    ("cloth:20", lambda: cloth(20), "implicit_euler", 0.01, 1e-3, None),
    ("cloth:40", lambda: cloth(40), "implicit_euler", 0.01, 1e-3, None),
    ("cloth:100", lambda: cloth(100), "implicit_euler", 0.01, 1e-2, None),
    # adaptive trials (issue 26: priced below their cost on small scenes); h caps the step only
    ("chain:2", lambda: chain(2), "implicit_euler", 0.1, 0.1, None, 1e-8),
    ("chain:2", lambda: chain(2), "implicit_euler", 0.1, 0.1, False, 1e-6),
    ("chain:20", lambda: chain(20), "implicit_euler", 0.1, 0.1, None, 1e-8),
    ("chain:20", lambda: chain(20), "extrapolated_euler", 0.1, 0.1, None, 1e-10),
    ("chain:20", lambda: chain(20), "extrapolated_euler", 0.1, 0.1, False, 1e-10),
    ("chain:20", lambda: chain(20), "dopri5", 0.1, 0.1, False, 1e-10),
    ("chain:200", lambda: chain(200), "rosenbrock", 0.1, 0.1, None, 1e-10),
    ("chain:200", lambda: chain(200), "extrapolated_euler", 0.1, 0.1, None, 1e-10),
]
QUICK = [
    ("chain:10", lambda: chain(10), "implicit_euler", 0.1, 1e-3, None),
    ("chain:100", lambda: chain(100), "rosenbrock", 0.01, 1e-3, None),
    ("cloth:20", lambda: cloth(20), "implicit_euler", 0.01, 1e-3, None),
    ("cloth:20", lambda: cloth(20), "implicit_euler", 0.01, 1e-3, False),
    ("chain:20", lambda: chain(20), "implicit_euler", 0.1, 0.1, None, 1e-8),
]


def measure(scene, build, method_name, interval, step, compiled, tolerance=0.0, *, repeats):
    """One row: the median of ``repeats`` intervals (adaptive at ``tolerance`` > 0, the controller carried on)."""
    setup = build()
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    dynamics = system.bind(np.zeros(setup.scene.dim))
    method = lib.make_method(method_name)
    result = lib.advance(dynamics, state, method, interval, step, compiled=compiled, tolerance=tolerance,
                         max_work=math.inf)  # (compiles, plans)
    times, units = [], []
    for _ in range(repeats):
        before = result.state
        started = time.perf_counter()
        result = lib.advance(dynamics, before, method, interval, step, compiled=compiled, tolerance=tolerance,
                             proposal=result.proposal, max_work=math.inf)
        times.append(time.perf_counter() - started)
        units.append(charged_work(result.plan, dynamics, before, method, result.linear_iterations,
                                  trials=result.substeps + result.rejected_steps))
    order = np.argsort(times)[len(times) // 2]
    seconds, work = times[order], units[order]
    return {"scene": scene, "method": method_name + (f" tol {tolerance:g}" if tolerance else ""),
            "path": result.path, "substeps": result.substeps,
            "linear_iterations": result.linear_iterations, "seconds": seconds, "units": work,
            "us_per_unit": seconds / work * 1e6, "default_limit_seconds": seconds / work * DEFAULT_MAX_WORK}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small scenes only (the tests' smoke run)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "work_units.json")
    args = parser.parse_args(argv)
    rows = [measure(*case, repeats=args.repeats) for case in (QUICK if args.quick else CASES)]
    write_json(args.out, {"machine": machine(), "rows": rows})
    print(f"machine: {machine()}")
    print(f"{'scene':<12}{'method':<32}{'path':<30}{'units':>12}{'time':>12}{'us/unit':>10}{'1e7 units':>12}")
    for row in rows:
        print(f"{row['scene']:<12}{row['method']:<32}{row['path']:<30}{row['units']:>12.4g}"
              f"{row['seconds'] * 1e3:>10.2f}ms{row['us_per_unit']:>10.2f}{row['default_limit_seconds']:>11.0f}s")
    spread = max(r["us_per_unit"] for r in rows) / min(r["us_per_unit"] for r in rows)
    print(f"\nslowest / fastest unit: {spread:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())

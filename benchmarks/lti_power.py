"""Linear scenes by matrix power against substep-by-substep stepping (factorized once), in one process.

A zero-rest-length chain (linear springs, gravity, linear damping) of ``n``
particles, implicit Euler, 1000 substeps per communication step: the time of
one communication step stepped substep by substep (the factors reused), the
first two through :func:`integrator.advance` (stepped and remembered, then the
power built) and a later one (one matrix-vector product).

Usage: python benchmarks/lti_power.py [--particles 22 40 100 128] [--substeps 1000] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import integrator as lib  # noqa: E402
from benchmarks.common import machine, write_json  # noqa: E402
from integrator.model.builders import chain  # noqa: E402


def linear_chain(n: int):
    setup = chain(n, stiffness=300.0, total_mass=0.2 * n, rest_length=0.0, linear_damping=0.1)
    system = lib.MassSpringSystem(setup.scene)
    return system, system.initial_state(setup.positions, np.full((n, 3), 0.05))


def timed(function):
    start = time.perf_counter()
    value = function()
    return time.perf_counter() - start, value


def measure(n: int, substeps: int) -> dict:
    system, state = linear_chain(n)
    dynamics, stepper, H = system.bind((0.4, -0.2, 1.0)), lib.LinearizedImplicitEuler(), 0.1
    h = H / substeps
    lib.advance(dynamics, state, stepper, H, h, stepwise=True)  # factorize once
    stepping, stepped = timed(lambda: lib.advance(dynamics, state, stepper, H, h, stepwise=True))
    first, _ = timed(lambda: lib.advance(dynamics, state, stepper, H, h))
    second, _ = timed(lambda: lib.advance(dynamics, state, stepper, H, h))
    later, powered = timed(lambda: lib.advance(dynamics, state, stepper, H, h))
    return dict(particles=n, dofs=system.ndof, substeps=substeps, stepping_seconds=stepping, first_seconds=first,
                second_seconds=second, later_seconds=later, path=powered.path, ratio=stepping / later,
                max_difference=float(np.max(np.abs(powered.state.x - stepped.state.x))))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, nargs="+", default=[22, 40, 100, 128])
    parser.add_argument("--substeps", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_lti_power.json")
    args = parser.parse_args(argv)
    rows = [measure(n, args.substeps) for n in args.particles]
    result = {"machine": machine(), "rows": rows}
    write_json(args.out, result)
    print(f"machine: {result['machine']}; implicit Euler, {args.substeps} substeps per communication step")
    print(f"{'dofs':>5} {'path':>16} {'stepping [ms]':>14} {'1st [ms]':>9} {'2nd [ms]':>9} {'later [ms]':>11} "
          f"{'stepping/later':>15} {'max |dx|':>9}")
    for r in rows:
        print(f"{r['dofs']:>5} {r['path']:>16} {r['stepping_seconds'] * 1e3:>14.1f} {r['first_seconds'] * 1e3:>9.1f} "
              f"{r['second_seconds'] * 1e3:>9.1f} {r['later_seconds'] * 1e3:>11.3f} {r['ratio']:>15.0f} "
              f"{r['max_difference']:>9.1e}")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

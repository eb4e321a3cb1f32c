"""Benchmarks of ParticleOnLine's cost, as ratios against baselines measured in the same run.

1. FMU overhead: ParticleOnLine (implicit Euler, one substep per communication step)
   against a no-op pythonfmu FMU with the same variables, both driven by
   fmpy.simulate_fmu over 20 000 communication steps (goal: at most 1.3x).
2. Substeps: 1000 substeps per communication step against one (goal: at most 2x).
3. Closed-form path against the generic sparse path of the library on the particle
   (goal: at least 100x).

Timing: a warm-up run, then the median of repeated runs, alternating contestants.
With ``--instructions`` (needs valgrind) the FMU overhead is also counted in
instructions, which a shared machine does not disturb: each FMU runs under
``valgrind --tool=callgrind`` for two numbers of steps, and the difference over
the difference in steps is the cost of one communication step (start-up cancels).
Writes JSON (default out/bench_fmu_overhead.json) and prints a table.

Usage: python benchmarks/fmu_overhead.py [--repeats 5] [--steps 20000] [--instructions] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmu  # noqa: E402
import integrator as lib  # noqa: E402
from benchmarks.common import machine, median_time, write_json  # noqa: E402


def build(dest: Path) -> tuple[Path, Path]:
    from pythonfmu import FmuBuilder

    particle = build_fmu.build("ParticleOnLine", dest)
    noop = FmuBuilder.build_FMU(ROOT / "benchmarks" / "noop_slave.py", dest=dest / "NoOpParticle.fmu")
    return particle, noop


def fmpy_run(fmu: Path, steps: int, **start_values):
    from fmpy import simulate_fmu

    interval = 1e-3
    return lambda: simulate_fmu(str(fmu), stop_time=steps * interval, output_interval=interval,
                                start_values=start_values)


def instructions_per_step(fmu: Path, work: Path, low: int = 2000, high: int = 12000, **start_values) -> float:
    """Instructions of one communication step of ``fmu`` under simulate_fmu, counted by callgrind.

    The hash seed is fixed, because Python's start-up and imports (hundreds of
    millions of instructions) otherwise vary by a few per mille between runs, which
    would not cancel in the difference; the wide gap of steps divides what remains.
    """
    counts = []
    environment = {**os.environ, "PYTHONHASHSEED": "0"}
    for steps in (low, high):
        out = work / f"callgrind.{fmu.stem}.{steps}"
        script = ("from fmpy import simulate_fmu\n"
                  f"simulate_fmu({str(fmu)!r}, stop_time={steps} * 1e-3, output_interval=1e-3, "
                  f"start_values={start_values!r})\n")
        subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable, "-c", script],
                       check=True, capture_output=True, env=environment)
        totals = re.search(r"^(?:summary|totals): (\d+)", out.read_text(), re.MULTILINE)
        counts.append(int(totals.group(1)))
    return (counts[1] - counts[0]) / (high - low)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20_000, help="communication steps per FMU run")
    parser.add_argument("--instructions", action="store_true",
                        help="also count the FMU overhead in instructions (valgrind's callgrind)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_fmu_overhead.json")
    args = parser.parse_args(argv)

    results = {"machine": machine(), "steps": args.steps, "repeats": args.repeats, "benchmarks": []}

    def record(name, contestant, baseline, goal, *, higher_is_better=False, unit="s"):
        ratio = contestant / baseline if not higher_is_better else baseline / contestant
        met = ratio >= goal if higher_is_better else ratio <= goal
        results["benchmarks"].append(dict(name=name, value=contestant, baseline=baseline, unit=unit, ratio=ratio,
                                          goal=goal, goal_kind="at least" if higher_is_better else "at most", met=met))

    with tempfile.TemporaryDirectory() as tmp:
        particle, noop = build(Path(tmp))
        one_substep = dict(k=1000.0, h=0.0, method="implicit_euler", fy=10.0)
        # alternate the contestants so that drift of a shared machine hits both
        t_noop, t_particle = [], []
        for _ in range(args.repeats):
            t_noop.append(median_time(fmpy_run(noop, args.steps), 1))
            t_particle.append(median_time(fmpy_run(particle, args.steps, **one_substep), 1))
        record("FMU overhead: ParticleOnLine vs no-op FMU (simulate_fmu, 1 substep/step)",
               statistics.median(t_particle), statistics.median(t_noop), 1.3)
        if args.instructions:
            if shutil.which("valgrind") is None:
                raise SystemExit("--instructions needs valgrind on the PATH")
            work = Path(tmp)
            particle_count = instructions_per_step(particle, work, **one_substep)
            noop_count = instructions_per_step(noop, work)
            record("FMU overhead in instructions per step (callgrind), ParticleOnLine vs no-op",
                   particle_count, noop_count, 1.3, unit="instructions per step")

        many = dict(one_substep, h=1e-6)  # 1000 substeps of a 1 ms communication step
        t_many, t_one = [], []
        for _ in range(args.repeats):
            t_one.append(median_time(fmpy_run(particle, args.steps // 4, **one_substep), 1))
            t_many.append(median_time(fmpy_run(particle, args.steps // 4, **many), 1))
        record("Substeps: 1000 vs 1 substep per communication step (simulate_fmu)",
               statistics.median(t_many), statistics.median(t_one), 2.0)

    for order in (1, 2):
        if order == 1:
            dynamics, state = lib.ParticleOnLineFirstOrder(k=1e3, fy=10.0), np.array([0.0, 0.0])
        else:
            system = lib.MassSpringSystem(lib.particle_on_line_scene(k=1e3))
            dynamics, state = system.bind((0.0, 10.0)), lib.SecondOrderState(np.zeros(2), np.zeros(2))
        stepper = lib.LinearizedImplicitEuler()
        for substeps in (1, 100):
            closed = median_time(lambda: [lib.advance(dynamics, state, stepper, 1e-3, 1e-3 / substeps) for _ in range(200)],
                                 args.repeats)
            # the generic sparse path: stepwise on the numpy path (stepped compiled, the
            # second-order particle is cheaper than this, see benchmarks/compiled_stepping.py)
            generic = median_time(
                lambda: [lib.advance(dynamics, state, stepper, 1e-3, 1e-3 / substeps, stepwise=True, compiled=False)
                         for _ in range(20)], args.repeats) * 10
            record(f"Closed form vs generic sparse path, order {order}, {substeps} substep(s) (library)",
                   closed, generic, 100.0, higher_is_better=True)

    write_json(args.out, results)
    print(f"machine: {results['machine']}")
    print(f"{'benchmark':<78} {'ratio':>9} {'goal':>12} {'met':>5}")
    for b in results["benchmarks"]:
        print(f"{b['name']:<78} {b['ratio']:>8.2f}x {b['goal_kind'] + ' ' + format(b['goal'], 'g') + 'x':>12} "
              f"{'yes' if b['met'] else 'NO':>5}")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

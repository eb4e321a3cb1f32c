"""What a communication step costs, against scene size and stiffness: MassSpring's default method and step.

For each built-in scene and spring stiffness ``k`` (the FMU's `k` parameter), one MassSpring instance
(in-process, the FMU's own code) takes communication steps of ``--step`` s from rest with the default
``implicit_euler`` at ``h = 1e-3`` (or ``--h``): after a first step (which pays for compiling and
factorizing), the median time of the next ``--steps`` steps is reported, with the solve path, the
linear-solver iterations of a step and the work units the step was charged. The table is the one
docs/scenes.md ("What a step costs") shows; a parameter study multiplies it by its steps and runs.

Usage: python benchmarks/step_cost.py [--scenes chain:100 cloth:20 ...] [--stiffness 1e2 1e4 1e6]
           [--steps 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_json  # noqa: E402
from fmu_src.mass_spring import MassSpring  # noqa: E402

DEFAULT_SCENES = ("chain:10", "chain:100", "chain:1000", "chain:10000", "cloth:10", "cloth:20", "cloth:30", "cloth:50")
DEFAULT_STIFFNESS = (1e2, 1e4, 1e6)


def measure(scene: str, k: float, step: float, h: float, steps: int) -> dict:
    """One scene at one stiffness: the median step time after the first step, and what the steps did."""
    slave = MassSpring(instance_name=f"{scene}@{k:g}")
    slave.scene, slave.k, slave.h = scene, float(k), float(h)
    slave.setup_experiment(0.0, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    if slave._refusal is not None:
        return {"scene": scene, "k": k, "refused": slave._refusal}
    t, times, iterations = 0.0, [], []
    for index in range(steps + 1):
        start = time.perf_counter()
        ok = slave.do_step(t, step)
        elapsed = time.perf_counter() - start
        if not ok:
            return {"scene": scene, "k": k, "refused": f"step {index + 1} refused (see the log)"}
        t += step
        if index:  # (the first pays for compiling and factorizing)
            times.append(elapsed)
            iterations.append(slave.linear_iterations)
    return {"scene": scene, "k": k, "seconds": statistics.median(times), "path": slave.solver_path,
            "iterations": int(statistics.median(iterations)), "substeps": slave.substeps}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=list(DEFAULT_SCENES))
    parser.add_argument("--stiffness", type=float, nargs="+", default=list(DEFAULT_STIFFNESS))
    parser.add_argument("--step", type=float, default=0.01, help="communication step, s")
    parser.add_argument("--h", type=float, default=1e-3, help="internal step, s")
    parser.add_argument("--steps", type=int, default=3, help="steps timed after the first")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    logging.getLogger("stiffspring.fmu").setLevel(logging.CRITICAL)  # (a refusal is in the table)
    print(f"per communication step of {args.step:g} s, implicit_euler at h = {args.h:g} s, median of {args.steps} "
          f"steps after the first; {machine()}")
    rows = [measure(scene, k, args.step, args.h, args.steps) for scene in args.scenes for k in args.stiffness]
    print("| scene | k [N/m] | time per step | solve path | CG iterations per step |")
    print("| --- | --- | --- | --- | --- |")
    for row in rows:
        if "refused" in row:
            print(f"| `{row['scene']}` | {row['k']:g} | refused: {row['refused']} | | |")
            continue
        seconds = row["seconds"]
        shown = f"{seconds * 1e3:.3g} ms" if seconds < 1 else f"{seconds:.3g} s"
        print(f"| `{row['scene']}` | {row['k']:g} | {shown} | {row['path']} | {row['iterations']} |")
    if args.json:
        write_json(args.json, {"machine": machine(), "step": args.step, "h": args.h, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())

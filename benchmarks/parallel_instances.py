"""Two MassSpring instances in one libcosim execution against one: do they step in parallel?

libcosim steps the slaves of an execution on its worker threads. Each ``fmi2DoStep`` of a
pythonfmu slave takes the Python interpreter's lock for the Python part of the step; the
kernels that advance the substeps release it (``nogil``), so two instances of a large scene
overlap on two cores while their substeps run. This times ``--steps`` communication steps of

1. one instance alone in an execution, and
2. two instances (no connections) in one execution,

from a fresh execution each, and prints the ratio (2) / (2 x (1)): 0.5 is perfect overlap, 1.0
none. Issue 24's goal: at most 0.6 on 2 cores, for two ``chain:2000`` instances.

Timing: the median of ``--repeats`` runs after a warm-up run (which also compiles or loads the
kernels); each run builds its execution anew (not timed) and times only the steps.

Usage: python benchmarks/parallel_instances.py [--scene chain:2000] [--steps 20] [--repeats 3]
       [--step 0.01] [--h 1e-3] [--method implicit_euler] [--fmu-dir DIR] [--out FILE]
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # single-threaded BLAS: must precede the numpy import

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_json  # noqa: E402

NS = 10**9  # libcosim counts time in integer nanoseconds
GOAL = 0.6  # two instances' time over twice one instance's (issue 24)


def execution_of(fmu: Path, instances: int, args):
    """A libcosim execution of ``instances`` unconnected MassSpring slaves set to ``args``' scene and method."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimSlave import CosimLocalSlave

    execution = CosimExecution.from_step_size(step_size=round(args.step * NS))
    for number in range(instances):
        index = execution.add_local_slave(CosimLocalSlave(fmu_path=str(fmu), instance_name=f"scene{number}"))
        references = {v.name.decode(): v.reference for v in execution.slave_variables(index)}
        assert execution.string_initial_value(index, references["scene"], args.scene)
        assert execution.string_initial_value(index, references["method"], args.method)
        assert execution.real_initial_value(index, references["h"], args.h)
        assert execution.real_initial_value(index, references["fx"], 1.0)
    return execution


def timed_steps(fmu: Path, instances: int, args) -> float:
    execution = execution_of(fmu, instances, args)
    assert execution.step(1), "libcosim's first step failed"  # (initialization and the first plan: not timed)
    started = time.perf_counter()
    assert execution.step(args.steps), "libcosim step failed"
    return time.perf_counter() - started


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="chain:2000")
    parser.add_argument("--method", default="implicit_euler")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--step", type=float, default=0.01, help="communication step, s")
    parser.add_argument("--h", type=float, default=1e-3, help="the FMU's substep, s")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--fmu-dir", type=Path, help="where MassSpring.fmu is (default: built into a temporary folder)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "parallel_instances.json")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as scratch:
        if args.fmu_dir is None:
            import build_fmu

            fmu = build_fmu.build("MassSpring", Path(scratch))
        else:
            fmu = args.fmu_dir / "MassSpring.fmu"
        times = {}
        for instances in (1, 2):
            timed_steps(fmu, instances, args)  # warm-up
            times[instances] = statistics.median(timed_steps(fmu, instances, args) for _ in range(args.repeats))
    ratio = times[2] / (2 * times[1])
    print(f"machine: {machine()}; {args.scene}, {args.method}, h = {args.h:g} s, {args.steps} communication steps "
          f"of {args.step:g} s, os.cpu_count() = {os.cpu_count()}")
    print(f"one instance {times[1] * 1e3:.1f} ms, two instances in one execution {times[2] * 1e3:.1f} ms: "
          f"{ratio:.2f} of running them one after the other (goal <= {GOAL}: {'met' if ratio <= GOAL else 'NOT met'})")
    write_json(args.out, {"machine": machine(), "scene": args.scene, "method": args.method, "h": args.h,
                          "steps": args.steps, "step": args.step, "seconds": {str(k): v for k, v in times.items()},
                          "ratio": ratio, "goal": GOAL})
    return 0


if __name__ == "__main__":
    sys.exit(main())

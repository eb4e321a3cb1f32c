"""Two MassSpring instances in one libcosim execution against one: do they step in parallel?

libcosim steps the slaves of an execution on its worker threads. Each ``fmi2DoStep`` of a
pythonfmu slave takes the Python interpreter's lock for the Python part of the step; the
kernels that advance the substeps release it (``nogil``), so two instances of a large scene
overlap on two cores while their substeps run. This times ``--steps`` communication steps of

1. one instance alone in an execution, and
2. two instances (no connections) in one execution,

from a fresh execution each, and prints the ratio (2) / (2 x (1)): 0.5 is perfect overlap, 1.0
none. Issue 24's goal: at most 0.6 on 2 cores, for two ``chain:2000`` instances.

libcosim's fixed-step algorithm steps the slaves on a pool of ``hardware_concurrency() - 1``
threads (src/cosim/algorithm/fixed_step_algorithm.cpp, ``max_threads_``; libcosimpy does not
expose the count): one worker on a 2-core machine, which steps the two slaves one after the
other whatever they release. So the same is also timed under a threaded master of its own: two
fmpy ``FMU2Slave`` instances, each stepped by its own Python thread (ctypes releases the
interpreter's lock for the call, pythonfmu takes it for the step's Python, the kernels release
it), as libcosim does on a machine with 3 cores or more, or a threaded Dask worker running two
runs of a study.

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


def threaded_steps(fmu: Path, instances: int, args) -> float:
    """``args.steps`` communication steps of ``instances`` fmpy instances, each stepped by its own thread."""
    import threading

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    unzipped = extract(str(fmu))
    description = read_model_description(unzipped)
    references = {v.name: v.valueReference for v in description.modelVariables}
    slaves = []
    for number in range(instances):
        slave = FMU2Slave(guid=description.guid, unzipDirectory=unzipped, instanceName=f"thread{number}",
                          modelIdentifier=description.coSimulation.modelIdentifier)
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.setString([references["scene"], references["method"]], [args.scene, args.method])
        slave.setReal([references["h"], references["fx"]], [args.h, 1.0])
        slave.exitInitializationMode()
        slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=args.step)  # (the first plan: not timed)
        slaves.append(slave)
    start = threading.Barrier(instances + 1)

    def run(slave):
        start.wait()
        for k in range(1, args.steps + 1):
            slave.doStep(currentCommunicationPoint=k * args.step, communicationStepSize=args.step)

    threads = [threading.Thread(target=run, args=(slave,)) for slave in slaves]
    for thread in threads:
        thread.start()
    start.wait()
    started = time.perf_counter()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - started
    for slave in slaves:
        slave.terminate()
        slave.freeInstance()
    return elapsed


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
        times, threaded = {}, {}
        for instances in (1, 2):
            timed_steps(fmu, instances, args)  # warm-up
            times[instances] = statistics.median(timed_steps(fmu, instances, args) for _ in range(args.repeats))
            threaded[instances] = statistics.median(threaded_steps(fmu, instances, args) for _ in range(args.repeats))
    ratio = times[2] / (2 * times[1])
    threaded_ratio = threaded[2] / (2 * threaded[1])
    print(f"machine: {machine()}; {args.scene}, {args.method}, h = {args.h:g} s, {args.steps} communication steps "
          f"of {args.step:g} s, os.cpu_count() = {os.cpu_count()} (libcosim's pool: {max(os.cpu_count() - 1, 1)} "
          "worker thread(s))")
    print(f"libcosim: one instance {times[1] * 1e3:.1f} ms, two instances in one execution {times[2] * 1e3:.1f} ms: "
          f"{ratio:.2f} of running them one after the other (goal <= {GOAL}: {'met' if ratio <= GOAL else 'NOT met'})")
    print(f"a thread per instance (fmpy): one {threaded[1] * 1e3:.1f} ms, two {threaded[2] * 1e3:.1f} ms: "
          f"{threaded_ratio:.2f} of one after the other (goal <= {GOAL}: "
          f"{'met' if threaded_ratio <= GOAL else 'NOT met'})")
    write_json(args.out, {"machine": machine(), "scene": args.scene, "method": args.method, "h": args.h,
                          "steps": args.steps, "step": args.step, "seconds": {str(k): v for k, v in times.items()},
                          "ratio": ratio, "goal": GOAL,
                          "threaded_seconds": {str(k): v for k, v in threaded.items()},
                          "threaded_ratio": threaded_ratio})
    return 0


if __name__ == "__main__":
    sys.exit(main())

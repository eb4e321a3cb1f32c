"""Parameter-study machinery: parallel speed-up with local workers, and the per-run overhead.

1. ``--runs`` short ParticleOnLine runs (different k) as a study with 2 local
   workers (``stiffspring study run``), against the same runs one after another
   in one fresh process (the FMU unzipped once, each run instantiated afresh, as
   a worker does), and against two such processes sharing the runs without the
   study machinery (what this machine's two cores give). All three are timed as
   fresh processes, start-up included. Goal (issue 6): the study takes at most
   0.6x the sequential time on 2 cores.
2. The per-run overhead of the study machinery (scheduling, the pipe to the
   worker, the SQLite transaction, the progress bar) for runs of about 0.1 s:
   the slope of the study's wall time over the number of runs (1 worker;
   ``N`` and ``2N`` runs, so that the workers' start-up cancels) minus the
   in-process time of one run. Goal: at most 20% of the run.

Both include everything a user waits for (start-up in 1, not in 2's slope).

Usage: python benchmarks/study_scaling.py [--runs 200] [--overhead-runs 20] [--out FILE]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import machine, write_json  # noqa: E402
from stiffspring import study  # noqa: E402
from stiffspring.runner import file_digest, run_point  # noqa: E402
from stiffspring.spec import load_spec  # noqa: E402

SPEC = """
fmu = "{fmu}"
stop_time = {stop_time}
step = 0.001
[start_values]
order = 2
method = "sdirk2"
h = 0.0
[sweep.grid]
k = [{ks}]
[input]
fy = 1.0
[summary]
y = ["final", "max"]
"""


def write_spec(directory: Path, fmu: Path, runs: int, stop_time: float, name: str) -> Path:
    path = directory / f"{name}.toml"
    ks = ", ".join(f"{100.0 + i:.1f}" for i in range(runs))
    path.write_text(SPEC.replace("{fmu}", str(fmu)).replace("{stop_time}", repr(stop_time)).replace("{ks}", ks))
    return path


#: A fresh interpreter running every ``processes``-th run of a spec, from run ``part`` on, one after another.
PLAIN_RUNS = ("import sys; from stiffspring.spec import load_spec; from stiffspring.runner import file_digest, run_point; "
              "s = load_spec(sys.argv[1]); d = file_digest(s.fmu); c = s.run_config(); "
              "part, processes = int(sys.argv[2]), int(sys.argv[3]); "
              "results = [run_point(d, p, c, fmu_path=str(s.fmu)) for p in s.points[part::processes]]; "
              "assert all(r['status'] == 'ok' for r in results)")


def plain_processes(spec_path: Path, processes: int) -> float:
    """Wall time of ``processes`` fresh processes sharing the runs, no study machinery, start-up included.

    One process is the sequential baseline; two are the machine's own parallel scaling.
    """
    import subprocess

    start = time.perf_counter()
    running = [subprocess.Popen([sys.executable, "-c", PLAIN_RUNS, str(spec_path), str(part), str(processes)])
               for part in range(processes)]
    if any(process.wait() != 0 for process in running):
        raise RuntimeError("a plain run failed")
    return time.perf_counter() - start


def in_study(spec_path: Path, directory: Path, workers: int, *, command: bool = False) -> float:
    """Wall time of the study: through the API in this process, or as the ``stiffspring`` command
    (a fresh process, start-up included, like :func:`plain_processes`)."""
    import subprocess

    db = directory / f"{spec_path.stem}-{workers}-{time.monotonic_ns()}.sqlite"
    start = time.perf_counter()
    if command:
        subprocess.run([sys.executable, "-m", "stiffspring.cli", "study", "run", str(spec_path), "--db", str(db),
                        "--workers", str(workers), "--no-progress"], check=True, stdout=subprocess.DEVNULL)
    else:
        study.run_study(spec_path, db, workers=workers, progress=False)
    elapsed = time.perf_counter() - start
    status = study.study_status(db)
    assert status["done"] == status["total"] and status["by_status"] == {"ok": status["total"]}
    return elapsed


def calibrate(directory: Path, fmu: Path, target: float) -> tuple[float, float]:
    """The stop time whose in-process run takes about ``target`` seconds, and that run's median time."""
    stop_time = 0.1
    for _ in range(6):
        spec = load_spec(write_spec(directory, fmu, 5, stop_time, "calibrate"))
        digest, config = file_digest(spec.fmu), spec.run_config()
        run_point(digest, spec.points[0], config, fmu_path=str(spec.fmu))
        seconds = statistics.median(run_point(digest, p, config, fmu_path=str(spec.fmu))["run_time"]
                                    for p in spec.points)
        if abs(seconds / target - 1.0) < 0.15:
            break
        stop_time *= target / seconds
    return stop_time, seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--run-seconds", type=float, default=0.1, help="length of each short run in part 1, s")
    parser.add_argument("--overhead-runs", type=int, default=20)
    parser.add_argument("--fmu", type=Path, default=ROOT / "dist" / "ParticleOnLine.fmu")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_study.json")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="stiffspring-bench-") as scratch:
        directory = Path(scratch)
        short_stop, short_seconds = calibrate(directory, args.fmu, args.run_seconds)
        spec = write_spec(directory, args.fmu, args.runs, short_stop, "parallel")
        one_by_one = plain_processes(spec, 1)
        parallel = in_study(spec, directory, workers=2, command=True)
        plain = plain_processes(spec, 2)

        long_stop, run_seconds = calibrate(directory, args.fmu, 0.1)
        half = write_spec(directory, args.fmu, args.overhead_runs, long_stop, "overhead-n")
        full = write_spec(directory, args.fmu, 2 * args.overhead_runs, long_stop, "overhead-2n")
        t_half, t_full = in_study(half, directory, workers=1), in_study(full, directory, workers=1)
    slope = (t_full - t_half) / args.overhead_runs
    overhead = slope - run_seconds
    result = {
        "machine": machine(),
        "parallel": {"runs": args.runs, "run_seconds": short_seconds, "sequential_seconds": one_by_one,
                     "study_2_workers_seconds": parallel, "ratio": parallel / one_by_one, "goal": 0.6,
                     "two_plain_processes_seconds": plain, "machine_ratio": plain / one_by_one},
        "overhead": {"runs": [args.overhead_runs, 2 * args.overhead_runs], "study_seconds": [t_half, t_full],
                     "run_seconds_in_process": run_seconds, "seconds_per_run_in_study": slope,
                     "overhead_seconds_per_run": overhead, "ratio": overhead / run_seconds, "goal": 0.2,
                     "fixed_startup_seconds": t_half - args.overhead_runs * slope},
    }
    write_json(args.out, result)
    p, o = result["parallel"], result["overhead"]
    print(f"machine: {result['machine']}")
    print(f"{p['runs']} runs of {p['run_seconds'] * 1e3:.0f} ms: one by one {p['sequential_seconds']:.2f} s, "
          f"study with 2 workers {p['study_2_workers_seconds']:.2f} s: ratio {p['ratio']:.2f} (goal <= 0.6); "
          f"two plain processes without the study: {p['two_plain_processes_seconds']:.2f} s, ratio {p['machine_ratio']:.2f}")
    print(f"runs of {o['run_seconds_in_process'] * 1e3:.0f} ms: {o['seconds_per_run_in_study'] * 1e3:.1f} ms each in "
          f"the study, overhead {o['overhead_seconds_per_run'] * 1e3:.1f} ms = {o['ratio']:.1%} (goal <= 20%); "
          f"fixed start-up {o['fixed_startup_seconds']:.2f} s")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Compiled stepping: the cost of a substep against a minimal compiled kernel, and the start-up of a fresh process.

1. Per substep, implicit Euler on a stiff hanging chain of 200 particles (``chain:200``,
   k = 1e5 N/m, h = 1e-4 s, 100 substeps per communication step of 0.01 s), measured
   (a) with a minimal one-call compiled kernel of the same step written for this chain
       only (forces, 3x3 spring blocks, block-tridiagonal elimination; numba, no
       generality, no checks), checked against the library's result;
   (b) through the library, compiled (``integrator.advance``) and in numpy (``compiled=False``);
   (c) through ``MassSpring.fmu`` in fmpy's ``FMU2Slave`` (``fmi2DoStep``): per substep
       (its marginal cost, from communication steps of 100 and of 1 substep) and the
       fixed cost of a communication step (a step of one substep less that substep), and
       of that step's time the part outside the kernel call (the call timed from Python,
       its entry and the first substep's cold caches inside it).
   Each runs a warm-up and then the repeats one communication step after the other from
   the initial state, so that all take the same steps (restoring a state for each would
   time the first step after ``fmi2SetFMUstate``, which plans again).
   Goals (issue 22): (c)'s substep at most 2x (a), and the fixed cost at most 30 us.
2. Start-up: a fresh process loads ``MassSpring.fmu`` (``chain:200``) and takes its
   first ``fmi2DoStep``; time from before ``import fmpy`` to the end of that step, with
   the kernels' cache warm (goal: at most 1 s) and cold (a new, empty cache folder:
   every kernel compiles).

Timing: a warm-up, then the median of ``--repeats``. Writes JSON (default
out/bench_compiled.json) and prints a table.

Usage: python benchmarks/compiled_stepping.py [--repeats 5] [--particles 200] [--out FILE]
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # single-threaded BLAS: must precede the numpy import

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmu  # noqa: E402
import integrator as lib  # noqa: E402
from benchmarks.common import machine, median_time, write_json  # noqa: E402
from integrator.model.builders import chain, with_spring_stiffness  # noqa: E402

STIFFNESS = 1e5   # N/m: h w = 2 sqrt(k / m) h = 0.9 at h = 1e-4 for chain:200 (m = 5 g)
INTERVAL, SUBSTEP = 0.01, 1e-4
START_UP_GOAL = 1.0  # s, first fmi2DoStep of a fresh process with a warm cache
SUBSTEP_GOAL = 2.0  # MassSpring.fmu's substep over the minimal kernel's (issue 22)
FIXED_COST_GOAL = 30e-6  # s, a communication step's cost outside its substeps (issue 22)
#: One-substep communication steps timed per repeat (each is tens of microseconds)
SHORT_STEPS = 40


@njit(cache=True)
def _inverse3(a, out):
    det = (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
           + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))
    out[0, 0] = (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) / det
    out[0, 1] = (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) / det
    out[0, 2] = (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) / det
    out[1, 0] = (a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]) / det
    out[1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) / det
    out[1, 2] = (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) / det
    out[2, 0] = (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]) / det
    out[2, 1] = (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) / det
    out[2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) / det


@njit(cache=True)
def minimal_chain_implicit_euler(x, v, mass, stiffness, rest, gravity, drag, h, steps):
    """``steps`` Baraff-Witkin implicit Euler steps of a chain pinned at particle 0, in place (x, v: (n, 3))."""
    n = x.shape[0]
    K = np.empty((n - 1, 3, 3))
    f = np.empty((n, 3))
    rhs = np.empty((n, 3))
    diagonal = np.empty((n, 3, 3))
    inverse = np.empty((n, 3, 3))
    dv = np.zeros((n, 3))
    u = np.empty(3)
    h2 = h * h
    for _ in range(steps):
        for i in range(n):
            for r in range(3):
                f[i, r] = mass * gravity[r]
        for r in range(3):
            f[n - 1, r] += drag[r]
        for s in range(n - 1):
            length = 0.0
            for r in range(3):
                u[r] = x[s, r] - x[s + 1, r]
                length += u[r] * u[r]
            length = np.sqrt(length)
            for r in range(3):
                u[r] /= length
            pull = -stiffness * (length - rest)
            for r in range(3):
                f[s, r] += pull * u[r]
                f[s + 1, r] -= pull * u[r]
            ratio = rest / length
            for r in range(3):
                for q in range(3):
                    K[s, r, q] = -stiffness * ((1.0 - ratio) * (1.0 if r == q else 0.0) + ratio * u[r] * u[q])
        # (M - h^2 K) dv = h (f + h K v) over the free particles 1..n-1, block tridiagonal
        for i in range(1, n):
            for r in range(3):
                total = f[i, r]
                for q in range(3):
                    kv = K[i - 1, r, q] * (v[i, q] - v[i - 1, q])
                    if i < n - 1:
                        kv += K[i, r, q] * (v[i, q] - v[i + 1, q])
                    total += h * kv
                rhs[i, r] = h * total
                for q in range(3):
                    value = -h2 * K[i - 1, r, q]
                    if i < n - 1:
                        value -= h2 * K[i, r, q]
                    diagonal[i, r, q] = value + (mass if r == q else 0.0)
        # forward elimination: D'_i = D_i - h^4 K_{i-1} D'^-1_{i-1} K_{i-1}, b'_i = b_i - h^2 K_{i-1} D'^-1_{i-1} b'_{i-1}
        _inverse3(diagonal[1], inverse[1])
        for i in range(2, n):
            for r in range(3):
                for q in range(3):
                    product = 0.0
                    for p in range(3):
                        for t in range(3):
                            product += K[i - 1, r, p] * inverse[i - 1, p, t] * K[i - 1, t, q]
                    diagonal[i, r, q] -= h2 * h2 * product
                total = 0.0
                for p in range(3):
                    for t in range(3):
                        total += K[i - 1, r, p] * inverse[i - 1, p, t] * rhs[i - 1, t]
                rhs[i, r] -= h2 * total
            _inverse3(diagonal[i], inverse[i])
        # back substitution: dv_i = D'^-1_i (b'_i - h^2 K_i dv_{i+1})
        for i in range(n - 1, 0, -1):
            for r in range(3):
                total = rhs[i, r]
                if i < n - 1:
                    for q in range(3):
                        total -= h2 * K[i, r, q] * dv[i + 1, q]
                u[r] = total
            for r in range(3):
                value = 0.0
                for q in range(3):
                    value += inverse[i, r, q] * u[q]
                dv[i, r] = value
        for i in range(1, n):
            for r in range(3):
                v[i, r] += dv[i, r]
                x[i, r] += h * v[i, r]


START_UP_SCRIPT = """
import sys, time
start = time.perf_counter()
sys.path.insert(0, {root!r})
from stiffspring.fmu_host import HostedFMU
fmu = HostedFMU({unzipped!r}, instance_name="start-up")
fmu.initialize({{"scene": "chain:{n}", "k": {k}, "h": {h}}})
assert fmu.step({interval}), fmu.refusals
print(time.perf_counter() - start, fmu.get("solver_path"))
fmu.close()
"""


def continuing(dynamics, state, method, **options):
    """A function advancing a state carried from ``state`` by one communication step per call."""
    carried = [state]

    def next_step():
        carried[0] = lib.advance(dynamics, carried[0], method, INTERVAL, SUBSTEP, **options).state

    return next_step


def start_up(unzipped: Path, particles: int, cache: str | None) -> tuple[float, str]:
    environment = dict(os.environ)
    if cache is not None:
        environment["STIFFSPRING_CACHE_DIR"] = cache
    script = START_UP_SCRIPT.format(root=str(ROOT), unzipped=str(unzipped), n=particles, k=STIFFNESS, h=SUBSTEP,
                                    interval=INTERVAL)
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=environment,
                               timeout=900)
    if completed.returncode != 0:
        raise RuntimeError(completed.stderr[-2000:])
    seconds, path = completed.stdout.split()
    return float(seconds), path


def outside_the_kernel(steps, count: int) -> tuple[float, float] | None:
    """Per step, ``(time, time outside the kernels' calls)`` of ``steps()`` (``count`` communication steps), or
    None where the FMU's calls did not go through this process's :class:`integrator.compiled.PreparedCall`."""
    from integrator.compiled import PreparedCall

    inside, original = [], PreparedCall.__call__

    def timed(self, *given):
        started = time.perf_counter()
        try:
            return original(self, *given)
        finally:
            inside.append(time.perf_counter() - started)

    PreparedCall.__call__ = timed
    try:
        started = time.perf_counter()
        steps()
        total = time.perf_counter() - started
    finally:
        PreparedCall.__call__ = original
    return (total / count, (total - sum(inside)) / count) if len(inside) == count else None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--particles", type=int, default=200)
    parser.add_argument("--skip-cold", action="store_true", help="do not measure the cold compile")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_compiled.json")
    args = parser.parse_args(argv)
    n = args.particles
    substeps = round(INTERVAL / SUBSTEP)

    setup = with_spring_stiffness(chain(n), STIFFNESS)
    system = lib.MassSpringSystem(setup.scene)
    state = system.initial_state(setup.positions)
    drag = np.zeros(3)
    dynamics = system.bind(drag)
    method = lib.LinearizedImplicitEuler()

    # (a) the minimal kernel, checked against the library
    mass = float(setup.scene.mass[0])
    gravity = np.array(setup.scene.gravity)
    rest = float(setup.scene.springs.rest_length[0])

    def minimal():
        x, v = setup.positions.copy(), np.zeros((n, 3))
        minimal_chain_implicit_euler(x, v, mass, STIFFNESS, rest, gravity, drag, SUBSTEP, substeps)
        return x

    library = lib.advance(dynamics, state, method, INTERVAL, SUBSTEP)
    difference = float(np.max(np.abs(minimal().ravel() - library.state.x)))
    # each timed below from the initial state on, one communication step after the other, as the FMU
    positions, velocities = setup.positions.copy(), np.zeros((n, 3))
    minimal_seconds = median_time(lambda: minimal_chain_implicit_euler(positions, velocities, mass, STIFFNESS, rest,
                                                                       gravity, drag, SUBSTEP, substeps),
                                  args.repeats) / substeps
    compiled_seconds = median_time(continuing(dynamics, state, method), args.repeats) / substeps
    numpy_seconds = median_time(continuing(dynamics, state, method, compiled=False), max(1, args.repeats // 2)) / substeps

    # (c) through the FMU
    with tempfile.TemporaryDirectory() as tmp:
        fmu_path = build_fmu.build("MassSpring", Path(tmp))
        from fmpy import extract

        unzipped = Path(extract(str(fmu_path), unzipdir=str(Path(tmp) / "unzipped")))
        from stiffspring.fmu_host import HostedFMU

        hosted = HostedFMU(unzipped, instance_name="bench")
        hosted.initialize({"scene": f"chain:{n}", "k": STIFFNESS, "h": SUBSTEP})
        # the same communication steps as the library's above (a warm-up, then the repeats, each
        # from where the last ended: the falling chain's later steps cost more than its first)
        long_step = median_time(lambda: hosted.step(INTERVAL), args.repeats)
        fmu_path_taken = hosted.get("solver_path")

        def short_steps():
            for _ in range(SHORT_STEPS):
                assert hosted.step(SUBSTEP), hosted.refusals

        short_step = median_time(short_steps, args.repeats) / SHORT_STEPS
        timed = [outside_the_kernel(short_steps, SHORT_STEPS) for _ in range(args.repeats)]
        # (the run of median time, and the part of it outside the kernel)
        timed_step, outside_seconds = (None, None) if None in timed else sorted(timed)[len(timed) // 2]
        fmu_seconds = (long_step - short_step) / (substeps - 1)  # the marginal cost of a substep
        fixed_seconds = short_step - fmu_seconds
        hosted.close()
        warm, warm_path = start_up(unzipped, n, None)
        cold = None
        if not args.skip_cold:
            with tempfile.TemporaryDirectory() as empty_cache:
                cold, _ = start_up(unzipped, n, empty_cache)

    rows = [
        ("minimal one-call kernel of this chain", minimal_seconds),
        ("library, compiled (integrator.advance)", compiled_seconds),
        ("library, numpy (compiled=False)", numpy_seconds),
        (f"MassSpring.fmu, fmi2DoStep ({fmu_path_taken})", fmu_seconds),
    ]
    fixed_ratio = fixed_seconds / FIXED_COST_GOAL
    result = {
        "machine": machine(), "particles": n, "stiffness": STIFFNESS, "substep": SUBSTEP, "substeps": substeps,
        "minimal_vs_library_max_difference": difference,
        "per_substep_seconds": {name: seconds for name, seconds in rows},
        "fmu_over_minimal": fmu_seconds / minimal_seconds,
        "fmu_step_seconds": {"one_substep": short_step, f"{substeps}_substeps": long_step, "fixed": fixed_seconds,
                             "one_substep_kernel_timed": timed_step, "one_substep_outside_the_kernel": outside_seconds},
        "goals": {"fmu_over_minimal": SUBSTEP_GOAL, "fixed_seconds": FIXED_COST_GOAL},
        "start_up": {"warm_seconds": warm, "warm_path": warm_path, "cold_seconds": cold, "goal_seconds": START_UP_GOAL},
    }
    write_json(args.out, result)
    print(f"machine: {result['machine']}; chain:{n}, k = {STIFFNESS:g} N/m, implicit Euler, h = {SUBSTEP:g} s, "
          f"{substeps} substeps per fmi2DoStep; minimal kernel vs library: max |dx| = {difference:.1e} m")
    print(f"{'per substep':<48}{'us':>10}{'/ minimal':>12}")
    for name, seconds in rows:
        print(f"{name:<48}{seconds * 1e6:>10.2f}{seconds / minimal_seconds:>12.2f}")
    ratio = result["fmu_over_minimal"]
    print(f"MassSpring.fmu fmi2DoStep of 1 substep {short_step * 1e6:.1f} us, of {substeps} substeps "
          f"{long_step * 1e6:.0f} us: fixed cost {fixed_seconds * 1e6:.1f} us; of the step of 1 substep, outside the "
          "kernel call: " + ("not measured (the FMU's kernels are not this process's)" if outside_seconds is None
                             else f"{outside_seconds * 1e6:.1f} of {timed_step * 1e6:.1f} us"))
    print(f"\ngoals: MassSpring.fmu per substep <= {SUBSTEP_GOAL:g}x the minimal kernel: {ratio:.2f}x, "
          f"{'met' if ratio <= SUBSTEP_GOAL else 'NOT met'}; a communication step's fixed cost <= "
          f"{FIXED_COST_GOAL * 1e6:g} us: {fixed_seconds * 1e6:.1f} us, {'met' if fixed_ratio <= 1 else 'NOT met'}")
    print(f"start-up, fresh process to the end of the first fmi2DoStep: warm cache {warm:.2f} s "
          f"(goal <= {START_UP_GOAL:g} s: {'met' if warm <= START_UP_GOAL else 'NOT met'}), "
          + ("cold cache not measured" if cold is None else f"cold cache (every kernel compiles) {cold:.1f} s"))
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

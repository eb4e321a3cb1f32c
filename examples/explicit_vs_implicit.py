"""The main job: ParticleOnLine through fmpy with implicit and explicit Euler at h k = 2.5.

Explicit Euler is stable on ``y' = fy - k y`` only for ``h k <= 2``; at
``h k = 2.5`` each step multiplies the distance from equilibrium by -1.5, so the
FMU refuses its first communication step (it would grow the decaying motion: not
physical) and says why, while implicit Euler settles on ``fy / k`` at the same
step. The explicit method's own steps, taken outside the FMU, show what it would
have returned. Prints a comparison table and writes a PNG.

Usage: python examples/explicit_vs_implicit.py [--fmu dist/ParticleOnLine.fmu] [--out out/explicit_vs_implicit.png]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from fmpy import simulate_fmu

import integrator as lib

ROOT = Path(__file__).resolve().parents[1]
K, H, FY = 1e4, 2.5e-4, 10.0  # h k = 2.5; equilibrium y = fy / k = 1 mm
STOP_TIME, INTERVAL = 0.6, 0.01  # 40 substeps of exactly h per communication step


def simulate(fmu: Path, method: str):
    return simulate_fmu(
        str(fmu), stop_time=STOP_TIME, output_interval=INTERVAL,
        start_values={"k": K, "h": H, "method": method, "fy": FY},
    )


def exact_y(t):
    return FY / K * (1.0 - np.exp(-K * t))


def unguarded_explicit_y(times):
    """Explicit Euler's own steps (the method itself, without the FMU's checks) at the output times."""
    dynamics, state, method = lib.ParticleOnLineFirstOrder(K, 0.0, FY), np.zeros(2), lib.ExplicitEuler()
    substeps = int(round(INTERVAL / H))
    ys = [0.0]
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in times[1:]:
            for _ in range(substeps):
                state = method.step(dynamics, state, H).state
            ys.append(state[1])
    return np.array(ys)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fmu", type=Path, default=ROOT / "dist" / "ParticleOnLine.fmu")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "explicit_vs_implicit.png")
    args = parser.parse_args(argv)
    logging.basicConfig(format="FMU says: %(message)s")

    implicit = simulate(args.fmu, "implicit_euler")
    explicit = simulate(args.fmu, "explicit_euler")  # refused at its first step (the message is logged)
    raw = unguarded_explicit_y(implicit["time"])
    print(f"\nParticleOnLine, k = {K:g} N/m, h = {H:g} s (h k = {H * K:g}), fy = {FY:g} N; "
          f"exact equilibrium y = {FY / K:g} m")
    print(f"{'t [s]':>8} {'exact y':>12} {'implicit y':>12} {'explicit FMU':>13} {'its own steps':>14}")
    explicit_y = dict(zip(np.round(explicit["time"], 9), explicit["y"]))
    for t, y, e_raw in zip(implicit["time"][::5], implicit["y"][::5], raw[::5]):
        e = explicit_y.get(round(t, 9))
        print(f"{t:8.2f} {exact_y(t):12.6g} {y:12.6g} {'(refused)' if e is None else f'{e:12.4g}':>13} {e_raw:14.4g}")
    print(f"explicit Euler: the FMU refused its first step at t = {explicit['time'][-1]:g} s (each substep would "
          f"multiply the distance from equilibrium by {1 - H * K:g}: not physical); implicit Euler reached "
          f"t = {implicit['time'][-1]:g} s with constraint error {implicit['constraint_error'][-1]:.6g} m")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    t = np.linspace(0, STOP_TIME, 500)
    # log10 on a linear axis: matplotlib's log axis overflows on a range reaching 1e300.
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        ax.plot(t[1:], np.log10(exact_y(t[1:])), "k-", lw=1, label="exact")
        ax.plot(implicit["time"], np.log10(implicit["constraint_error"]), "o-", ms=3, label="implicit Euler (FMU)")
        finite = np.isfinite(raw) & (raw != 0)
        ax.plot(implicit["time"][finite], np.log10(np.abs(raw[finite])), "s--", ms=3,
                label="explicit Euler's own steps")
    ax.axvline(explicit["time"][-1], color="C1", ls=":", lw=1)
    ax.annotate("the FMU refuses explicit Euler's\nfirst step: it would grow\nthe decaying motion",
                (explicit["time"][-1], 0.0), xytext=(0.55 * STOP_TIME, 60.0), textcoords="data", color="C1",
                fontsize=9, arrowprops=dict(arrowstyle="->", color="C1", lw=0.8))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("log10 of the distance from the line |y| / m")
    ax.set_title(f"ParticleOnLine at h k = {H * K:g}: explicit Euler would explode, implicit settles")
    ax.legend(loc="upper left")
    ax.grid(True, alpha=0.3)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"plot written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

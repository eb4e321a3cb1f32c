"""The main job: ParticleOnLine through fmpy with implicit and explicit Euler at h k = 2.5.

Explicit Euler is stable on ``y' = fy - k y`` only for ``h k <= 2``; at
``h k = 2.5`` each step multiplies the distance from equilibrium by -1.5 until the
state overflows and the FMU refuses the step, while implicit Euler settles on
``fy / k`` at the same step. Prints a comparison table and writes a PNG.

Usage: python examples/explicit_vs_implicit.py [--fmu dist/ParticleOnLine.fmu] [--out out/explicit_vs_implicit.png]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from fmpy import simulate_fmu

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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fmu", type=Path, default=ROOT / "dist" / "ParticleOnLine.fmu")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "explicit_vs_implicit.png")
    args = parser.parse_args(argv)
    logging.basicConfig(format="FMU says: %(message)s")

    implicit = simulate(args.fmu, "implicit_euler")
    explicit = simulate(args.fmu, "explicit_euler")
    print(f"\nParticleOnLine, k = {K:g} N/m, h = {H:g} s (h k = {H * K:g}), fy = {FY:g} N; "
          f"exact equilibrium y = {FY / K:g} m")
    print(f"{'t [s]':>8} {'exact y':>12} {'implicit y':>12} {'explicit y':>12}")
    explicit_y = dict(zip(np.round(explicit["time"], 9), explicit["y"]))
    for t, y in zip(implicit["time"][::5], implicit["y"][::5]):
        e = explicit_y.get(round(t, 9))
        print(f"{t:8.2f} {exact_y(t):12.6g} {y:12.6g} {'(stopped)' if e is None else f'{e:12.4g}':>12}")
    print(f"explicit Euler stopped at t = {explicit['time'][-1]:g} s (the FMU refused the non-finite state); "
          f"implicit Euler reached t = {implicit['time'][-1]:g} s with "
          f"constraint error {implicit['constraint_error'][-1]:.6g} m")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    t = np.linspace(0, STOP_TIME, 500)
    # log10 on a linear axis: matplotlib's log axis overflows on a range reaching 1e300.
    with np.errstate(divide="ignore"):
        ax.plot(t[1:], np.log10(exact_y(t[1:])), "k-", lw=1, label="exact")
        ax.plot(implicit["time"], np.log10(implicit["constraint_error"]), "o-", ms=3, label="implicit Euler")
        ax.plot(explicit["time"], np.log10(explicit["constraint_error"]), "s-", ms=3, label="explicit Euler")
    ax.axvline(explicit["time"][-1], color="C1", ls=":", lw=1)
    ax.annotate("explicit run refused:\nstate overflowed", (explicit["time"][-1], 60), xytext=(6, 0),
                textcoords="offset points", color="C1", fontsize=9)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("log10 of the distance from the line |y| / m")
    ax.set_title(f"ParticleOnLine at h k = {H * K:g}: explicit Euler explodes, implicit Euler settles")
    ax.legend(loc="upper left")
    ax.grid(True, alpha=0.3)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"plot written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

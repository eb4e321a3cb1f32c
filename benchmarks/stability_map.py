"""Stability map: every method over step size x stiffness, blow-up or not, and the energy growth.

For each method, each step ``h`` and each stiffness ``k`` (both on log grids)
it takes ``--steps`` steps of

* first order: decay ``x' = -k x`` from ``x = 1`` ("energy" ``x^2``);
* second order: the undamped particle on the line, ``m y'' = -k y`` with
  ``m = 1`` from ``y = 1`` (energy ``(m v^2 + k y^2) / 2``),

through :func:`integrator.advance` (the closed-form path: exactly the
stepwise result, see the tests), and records the energy ratio ``E_n / E_0``;
a non-finite state or a ratio above 1e6 counts as a blow-up. The PNG shows
``log10(E_n / E_0)`` per method (white: energy kept, blue: damped, red: grown)
with blow-ups marked, and the method's stated stability bound as a line.

Usage: python benchmarks/stability_map.py [--points 23] [--steps 100] [--out-dir out]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import integrator as lib  # noqa: E402
from benchmarks.common import write_json  # noqa: E402

BLOW_UP_RATIO = 1e6


def energy_ratio(method: str, order: int, h: float, k: float, steps: int) -> float:
    stepper = lib.make_method(method)
    try:
        with np.errstate(all="ignore"):
            if order == 1:
                result = lib.advance(lib.Decay(k), np.array([1.0]), stepper, steps * h, h)
                return float(result.state[0] ** 2)
            system = lib.MassSpringSystem(lib.particle_on_line_scene(k=k, m=1.0))
            state = lib.SecondOrderState(np.array([0.0, 1.0]), np.array([0.0, 0.0]))
            result = lib.advance(system.bind((0.0, 0.0)), state, stepper, steps * h, h)
            return float(sum(system.energy(result.state)) / sum(system.energy(state)))
    except lib.StepFailure:
        return math.inf


def stability_map(points: int, steps: int) -> dict:
    steps_h = np.logspace(-4, 2, points)
    stiffness = np.logspace(0, 8, max(3, points * 2 // 3))
    maps = []
    for order in (1, 2):
        for method in lib.METHODS:
            if order == 1 and method == "symplectic_euler":
                continue
            ratios = [[energy_ratio(method, order, h, k, steps) for h in steps_h] for k in stiffness]
            stepper = lib.make_method(method)
            maps.append(dict(method=method, order=order, stability=stepper.stability,
                             bound_h_times_rate=stepper.stable_step_limit(order, 1.0),
                             energy_ratio=ratios,
                             blow_ups=int(sum(not (math.isfinite(r) and r <= BLOW_UP_RATIO) for row in ratios for r in row))))
    return dict(steps=steps, h=steps_h.tolist(), k=stiffness.tolist(), blow_up_ratio=BLOW_UP_RATIO, maps=maps)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = result["maps"]
    columns = 4
    rows = math.ceil(len(maps) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.4 * rows), squeeze=False,
                               layout="constrained")
    h, k = np.array(result["h"]), np.array(result["k"])
    image = None
    for axis, entry in zip(axes.flat, maps):
        ratios = np.array(entry["energy_ratio"], dtype=float)
        blown = ~(np.isfinite(ratios) & (ratios <= result["blow_up_ratio"]))
        with np.errstate(divide="ignore"):
            shown = np.clip(np.log10(np.where(blown, result["blow_up_ratio"], np.maximum(ratios, 1e-300))), -16, 6)
        image = axis.pcolormesh(h, k, shown, cmap="RdBu_r", vmin=-16, vmax=16, shading="nearest")
        hh, kk = np.meshgrid(h, k)
        axis.scatter(hh[blown], kk[blown], marker="x", s=8, color="black", linewidths=0.6)
        rate = k if entry["order"] == 1 else np.sqrt(k)  # h k or h w at the bound
        bound = entry["bound_h_times_rate"]
        if 0 < bound < math.inf:
            axis.plot(bound / rate, k, color="black", linewidth=1, label="stated bound")
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlim(h[0], h[-1])
        form = "x' = -k x" if entry["order"] == 1 else "y'' = -k y"
        axis.set_title(f"{entry['method']} ({form}), {entry['blow_ups']} blow-ups", fontsize=8)
        axis.set_xlabel("step h [s]", fontsize=8)
        axis.set_ylabel("stiffness k", fontsize=8)
        axis.tick_params(labelsize=7)
    for axis in list(axes.flat)[len(maps):]:
        axis.axis("off")
    figure.colorbar(image, ax=axes.ravel().tolist(), shrink=0.6,
                    label=f"log10 energy ratio after {result['steps']} steps (x: blow-up)")
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=25, help="step sizes on the grid (stiffness: 2/3 as many)")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out-dir", type=Path, default=ROOT / "out")
    args = parser.parse_args(argv)
    result = stability_map(args.points, args.steps)
    write_json(args.out_dir / "stability_map.json", result)
    plot(result, args.out_dir / "stability_map.png")
    print(f"{'method':<24}{'order':>6}{'blow-ups':>10}  stated stability")
    for entry in result["maps"]:
        print(f"{entry['method']:<24}{entry['order']:>6}{entry['blow_ups']:>10}  {entry['stability']}")
    print(f"written: {args.out_dir / 'stability_map.json'}, {args.out_dir / 'stability_map.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

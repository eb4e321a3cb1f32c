"""Stability map: every method over step size x stiffness, blow-up or not, and the energy growth; and a nonlinear panel.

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

The nonlinear panel (issue 22): every method at fixed steps ``h`` from 0.05 s
down (:data:`NONLINEAR_STEPS`, each a whole fraction of the communication
step) on two stiff nonlinear scenes of ``benchmarks/stiff_scenes.py``, the
hanging chain (k = 1e6, at rest in static equilibrium, dragged sideways at
its free end) and the falling cloth (cloth:10, k = 1e4, from flat, dragged
at its handle corner), both over ``--seconds`` (0.5 s), through
:func:`integrator.advance` once per communication step of 0.05 s as a
co-simulation steps it. Each run is classified against a tight reference
(scipy DOP853 at rtol = atol = 1e-10, checked against our ``dopri5`` at
tolerance 1e-10) from what a co-simulation sees at the communication points:

* ``physical``: every output returned, the handle within
  :data:`HANDLE_FRACTION` (10%) of the reference handle's excursion (its
  largest distance from where it started) at every output, and the largest
  spring strain at the outputs within :data:`STRAIN_FACTOR` (10x) the
  reference's;
* ``redone``: physical, and the method redid steps (``rejected_steps > 0``);
* ``refused``: :class:`integrator.StepFailure` at some communication step;
* ``wrong``: every step returned OK but the state is not physical -- the
  failure this project must never have;
* ``crashed``: any other exception (a bug, with its message in the JSON).

Why 10% (``--handle-fraction`` changes it): the least accurate correct
method here, implicit Euler solved exactly (``implicit_euler_newton``), stays
within 8% of the excursion at every ``h`` of the grid on the chain (7.7%) and from
1/60 s down on the cloth (8.1%); at 0.025 and 0.05 s on the cloth it is 10.4% and
15.8% off with strains below the reference's, correct steps too coarse for the
classifier, which calls them wrong (2026-12-18); so a method whose steps are right
passes wherever implicit Euler's accuracy does; the linearized methods at the same
steps were off by 10% to 1e6 of the excursion, most of them with strains far
beyond 10x. Between 10% and about 30% with physical strains lie the
linearized first- and second-order methods at 0.005-0.025 s: their
linearization costs them 10x the exact solve's error there, which a
co-simulation cannot tell from a right answer. The PNG ``stability_map_nonlinear.png`` draws a
grid per scene (method x h, one colour per class, ``wrong`` in red, each
cell annotated with its handle error as a fraction of the excursion); the
classes and the measures behind them are in the JSON under ``nonlinear``.

Usage: python benchmarks/stability_map.py [--points 23] [--steps 100] [--panels linear nonlinear]
                                          [--seconds 0.5] [--h 0.05 0.01 ...] [--scenes hanging_chain ...]
                                          [--handle-fraction 0.1] [--out-dir out]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import integrator as lib  # noqa: E402
from benchmarks.common import write_json  # noqa: E402
from benchmarks.stiff_scenes import DRAG, falling_cloth, handle_dofs, hanging_chain  # noqa: E402
from integrator.model.builders import max_strain  # noqa: E402

BLOW_UP_RATIO = 1e6

COMMUNICATION_STEP = 0.05  # s: one advance() per communication step, as a co-simulation steps
#: the nonlinear panel's fixed steps, s: whole fractions of the communication step (0.02 would be 1/60 again)
NONLINEAR_STEPS = (0.05, 0.025, 1.0 / 60.0, 0.01, 0.005, 0.002, 0.001)
NONLINEAR_SECONDS = 0.5  # s simulated per run
HANDLE_FRACTION = 0.1  # physical: the handle within this fraction of the reference handle's excursion
STRAIN_FACTOR = 10.0  # physical: the largest strain at most this many times the reference's
REFERENCE_TOLERANCE = 1e-10  # rtol = atol of the reference (scipy DOP853) and of its check (our dopri5)
#: the reference and its check may differ by at most this fraction of the classification's margin
REFERENCE_AGREEMENT = 1e-3
CLASSES = ("physical", "redone", "refused", "wrong", "crashed")
CLASS_COLOURS = {"physical": "#4daf4a", "redone": "#a6d96a", "refused": "#9e9e9e", "wrong": "#e41a1c",
                 "crashed": "#000000"}
#: the nonlinear panel's scenes by key
NONLINEAR_SCENES: dict[str, Callable[[], lib.SceneSetup]] = {"hanging_chain": hanging_chain,
                                                            "falling_cloth": falling_cloth}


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


# -- the nonlinear panel ------------------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """What a co-simulation sees of a run at the communication points (the initial one included).

    ``handle`` shape (outputs + 1, dim); ``strain`` shape (outputs + 1,): the largest spring strain.
    """

    handle: np.ndarray
    strain: np.ndarray
    rejected_steps: int = 0

    @classmethod
    def of(cls, seen: list[tuple[np.ndarray, float]], rejected_steps: int = 0) -> "Trajectory":
        """From :func:`observe`'s ``(handle, strain)`` per communication point."""
        return cls(np.array([handle for handle, _ in seen]), np.array([strain for _, strain in seen]), rejected_steps)


def observe(setup: lib.SceneSetup, positions: np.ndarray) -> tuple[np.ndarray, float]:
    """The handle's position, shape (dim,), and the largest strain at ``positions``, shape (n * dim,)."""
    scene = setup.scene
    with np.errstate(all="ignore"):
        return positions[handle_dofs(scene)].copy(), max_strain(scene, positions.reshape(-1, scene.dim))


def stepped(setup: lib.SceneSetup, method: lib.Method, h: float, seconds: float, *, tolerance: float = 0.0) -> Trajectory:
    """``method`` at steps of at most ``h`` (adaptive with ``tolerance > 0``), one advance per communication step.

    A fresh system per run: nothing one run plans or remembers reaches the next. Raises what advance raises.
    """
    system = lib.MassSpringSystem(setup.scene)
    dynamics = system.bind(DRAG)
    state = system.initial_state(setup.positions, setup.velocities)
    proposal = lib.StepProposal()
    seen = [observe(setup, state.x)]
    rejected = 0
    for _ in range(round(seconds / COMMUNICATION_STEP)):
        with np.errstate(all="ignore"):
            result = lib.advance(dynamics, state, method, COMMUNICATION_STEP, h, tolerance=tolerance,
                                 proposal=proposal)
        state, proposal = result.state, result.proposal
        rejected += result.rejected_steps
        seen.append(observe(setup, state.x))
    return Trajectory.of(seen, rejected)


def reference_run(setup: lib.SceneSetup, seconds: float) -> Trajectory:
    """scipy DOP853 at :data:`REFERENCE_TOLERANCE` on the library's first-order right-hand side."""
    system = lib.MassSpringSystem(setup.scene)
    dynamics = system.bind(DRAG)
    state = system.initial_state(setup.positions, setup.velocities)
    grid = COMMUNICATION_STEP * np.arange(round(seconds / COMMUNICATION_STEP) + 1)
    solution = solve_ivp(dynamics.first_order_rhs, (0.0, grid[-1]), state.flat(), method="DOP853", t_eval=grid,
                         rtol=REFERENCE_TOLERANCE, atol=REFERENCE_TOLERANCE)
    if not solution.success:
        raise RuntimeError(f"{setup.name}: the reference failed: {solution.message}")
    return Trajectory.of([observe(setup, y[:system.ndof]) for y in solution.y.T])


def excursion(reference: Trajectory) -> float:
    """The reference handle's largest distance from where it started, m."""
    return float(np.max(np.linalg.norm(reference.handle - reference.handle[0], axis=1)))


def classify(run: Trajectory, reference: Trajectory, handle_fraction: float = HANDLE_FRACTION) -> dict:
    """``class`` (physical, redone or wrong) and the measures behind it."""
    with np.errstate(all="ignore"):
        error = float(np.max(np.linalg.norm(run.handle - reference.handle, axis=1)))
    fraction = error / excursion(reference)
    strain_ratio = float(np.max(run.strain)) / float(np.max(reference.strain))
    # a NaN compares False: not physical
    physical = bool(fraction <= handle_fraction and strain_ratio <= STRAIN_FACTOR)
    kind = ("redone" if run.rejected_steps else "physical") if physical else "wrong"
    return {"class": kind, "handle_error": error, "handle_error_fraction": fraction,
            "max_strain": float(np.max(run.strain)), "strain_ratio": strain_ratio,
            "rejected_steps": run.rejected_steps}


def nonlinear_cell(setup: lib.SceneSetup, method: str, h: float, seconds: float, reference: Trajectory,
                   handle_fraction: float) -> dict:
    """One run of the panel, classified."""
    cell = {"method": method, "h": h}
    try:
        cell.update(classify(stepped(setup, lib.make_method(method), h, seconds), reference, handle_fraction))
    except lib.StepFailure as failure:
        cell.update({"class": "refused", "message": str(failure)[:300]})
    except Exception as failure:  # noqa: BLE001 - a crash is a finding of the panel, not the end of it
        cell.update({"class": "crashed", "message": f"{type(failure).__name__}: {failure}"[:300]})
    return cell


def nonlinear_panel(scenes: list[str], steps: tuple[float, ...], seconds: float, *,
                    handle_fraction: float = HANDLE_FRACTION) -> dict:
    """Every method of ``lib.METHODS`` x ``steps`` on each scene, classified (see the module docstring)."""
    found = []
    for key in scenes:
        setup = NONLINEAR_SCENES[key]()
        reference = reference_run(setup, seconds)
        check = stepped(setup, lib.make_method("dopri5"), 0.0, seconds, tolerance=REFERENCE_TOLERANCE)
        discrepancy = float(np.max(np.linalg.norm(check.handle - reference.handle, axis=1)))
        margin = handle_fraction * excursion(reference)
        if not discrepancy <= REFERENCE_AGREEMENT * margin:
            raise SystemExit(f"{key}: the reference (scipy DOP853) and its check (dopri5) differ by {discrepancy:.2e} m "
                             f"on the handle, more than {REFERENCE_AGREEMENT:g} of the classification's margin "
                             f"({margin:.2e} m): the classes would mean nothing")
        cells = [nonlinear_cell(setup, method, h, seconds, reference, handle_fraction)
                 for method in lib.METHODS for h in steps]
        found.append({"scene": key, "name": setup.name, "particles": setup.scene.n_particles,
                      "reference": f"scipy DOP853 rtol=atol={REFERENCE_TOLERANCE:g}",
                      "reference_check": f"dopri5 tolerance={REFERENCE_TOLERANCE:g}",
                      "reference_discrepancy": discrepancy, "excursion": excursion(reference),
                      "reference_max_strain": float(np.max(reference.strain)), "cells": cells})
    return {"classes": list(CLASSES), "communication_step": COMMUNICATION_STEP, "seconds": seconds,
            "h": list(steps), "methods": list(lib.METHODS), "handle_fraction": handle_fraction,
            "strain_factor": STRAIN_FACTOR, "scenes": found}


def plot_nonlinear(panel: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    methods, steps, scenes = panel["methods"], panel["h"], panel["scenes"]
    figure, axes = plt.subplots(1, len(scenes), figsize=(0.9 * len(steps) * len(scenes) + 3, 0.42 * len(methods) + 2),
                                squeeze=False, layout="constrained")
    colours = ListedColormap([CLASS_COLOURS[kind] for kind in CLASSES])
    for axis, scene in zip(axes.flat, scenes):
        cells = {(c["method"], c["h"]): c for c in scene["cells"]}
        grid = np.array([[CLASSES.index(cells[m, h]["class"]) for h in steps] for m in methods])
        axis.imshow(grid, cmap=colours, vmin=-0.5, vmax=len(CLASSES) - 0.5, aspect="auto")
        for i, method in enumerate(methods):
            for j, h in enumerate(steps):
                cell = cells[method, h]
                if "handle_error_fraction" in cell:
                    text = f"{cell['handle_error_fraction']:.2g}\n{cell['strain_ratio']:.2g}x"
                    axis.text(j, i, text, ha="center", va="center", fontsize=5.5,
                              color="white" if cells[method, h]["class"] in ("wrong", "crashed") else "black")
        axis.set_xticks(range(len(steps)), [f"{h:.3g}" for h in steps], fontsize=7)
        axis.set_yticks(range(len(methods)), methods, fontsize=7)
        axis.set_xlabel("fixed step h [s]", fontsize=8)
        axis.set_title(f"{scene['name']}, {panel['seconds']:g} s; handle excursion {scene['excursion']:.2g} m, "
                       f"reference strain {scene['reference_max_strain']:.2g}", fontsize=8)
    figure.legend(handles=[Patch(color=CLASS_COLOURS[kind], label=kind) for kind in CLASSES], loc="outside lower center",
                  ncols=len(CLASSES), fontsize=8)
    figure.suptitle(f"every method at fixed h, one advance per {panel['communication_step']:g} s communication step; "
                    f"physical: handle within {panel['handle_fraction']:.0%} of its excursion and strain within "
                    f"{panel['strain_factor']:g}x the reference's (cells: handle error / excursion, "
                    "max strain / the reference's)", fontsize=8)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def print_nonlinear(panel: dict) -> None:
    steps = panel["h"]
    for scene in panel["scenes"]:
        print(f"\n## {scene['name']}: handle excursion {scene['excursion']:.3g} m, reference strain "
              f"{scene['reference_max_strain']:.3g} (reference {scene['reference']}, its distance to "
              f"{scene['reference_check']}: {scene['reference_discrepancy']:.1e} m)")
        print(f"{'method':<24}" + "".join(f"{'h=' + format(h, '.3g'):>10}" for h in steps))
        cells = {(c["method"], c["h"]): c for c in scene["cells"]}
        for method in panel["methods"]:
            print(f"{method:<24}" + "".join(f"{cells[method, h]['class']:>10}" for h in steps))
        counts = {kind: sum(c["class"] == kind for c in scene["cells"]) for kind in CLASSES}
        print("  " + ", ".join(f"{kind}: {count}" for kind, count in counts.items()))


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
    figure.suptitle(f"Energy after {result['steps']} steps over the energy at the start, per step h and stiffness k: "
                    "blue, energy lost (the deeper, the more the method damps the oscillation); white, energy kept; "
                    f"red, energy created; x, a blow-up (a ratio above {result['blow_up_ratio']:g} or not finite); "
                    "black line, the method's stated stability bound", fontsize=8, wrap=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=25, help="step sizes on the grid (stiffness: 2/3 as many)")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--panels", nargs="+", choices=("linear", "nonlinear"), default=["linear", "nonlinear"],
                        help="the linear map (method x h x k) and/or the nonlinear panel (method x h on stiff scenes)")
    parser.add_argument("--seconds", type=float, default=NONLINEAR_SECONDS,
                        help="nonlinear panel: simulated time per run, s (a multiple of the 0.05 s communication step)")
    parser.add_argument("--h", type=float, nargs="+", default=list(NONLINEAR_STEPS),
                        help="nonlinear panel: the fixed steps, s")
    parser.add_argument("--scenes", nargs="+", choices=tuple(NONLINEAR_SCENES), default=list(NONLINEAR_SCENES),
                        help="nonlinear panel: the scenes")
    parser.add_argument("--handle-fraction", type=float, default=HANDLE_FRACTION,
                        help="nonlinear panel: physical if the handle stays within this fraction of its excursion")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "out")
    args = parser.parse_args(argv)
    if not (args.seconds >= COMMUNICATION_STEP and math.isclose(args.seconds / COMMUNICATION_STEP,
                                                                 round(args.seconds / COMMUNICATION_STEP))):
        parser.error(f"--seconds must be a positive multiple of the communication step {COMMUNICATION_STEP:g} s, "
                     f"got {args.seconds:g}")
    if not args.handle_fraction > 0:
        parser.error(f"--handle-fraction must be positive, got {args.handle_fraction:g}")
    if not all(0 < h <= COMMUNICATION_STEP for h in args.h):
        parser.error(f"every --h must be in (0, {COMMUNICATION_STEP:g}] s, got {args.h}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    result, written = {}, [args.out_dir / "stability_map.json"]
    if "linear" in args.panels:
        result = stability_map(args.points, args.steps)
        plot(result, args.out_dir / "stability_map.png")
        written.append(args.out_dir / "stability_map.png")
        print(f"{'method':<24}{'order':>6}{'blow-ups':>10}  stated stability")
        for entry in result["maps"]:
            print(f"{entry['method']:<24}{entry['order']:>6}{entry['blow_ups']:>10}  {entry['stability']}")
    if "nonlinear" in args.panels:
        result["nonlinear"] = nonlinear_panel(args.scenes, tuple(args.h), args.seconds,
                                              handle_fraction=args.handle_fraction)
        plot_nonlinear(result["nonlinear"], args.out_dir / "stability_map_nonlinear.png")
        written.append(args.out_dir / "stability_map_nonlinear.png")
        print_nonlinear(result["nonlinear"])
    write_json(args.out_dir / "stability_map.json", result)
    print(f"written: {', '.join(str(path) for path in written)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

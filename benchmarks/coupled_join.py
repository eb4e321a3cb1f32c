"""Two scenes joined by ports: a hanging chain cut in two, coupled, against the whole chain in one FMU.

The upper half keeps the pinned top and has a force port ``cut`` on its last particle; the lower
half starts with a massless copy of that particle as its motion port ``top``. Each communication
step the lower half follows the cut particle's position and velocity, and the cut particle is
pulled by the lower half's mean pull of the step before (libcosim's fixed-step coupling: every
output of one step feeds the next). The free end of the chain is dragged sideways by a constant
force in both. Prints, per stiffness, the largest communication step at which the pair stays
within 10 times the whole chain's swing (bisected over steps that divide the run), and the pair's
error against the whole chain at a few steps.

Usage: python benchmarks/coupled_join.py [--stiffness 1e2 1e3 1e4 1e5] [--seconds 2]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fmu_src.scene_fmu import scene_slave  # noqa: E402

N, CUT = 20, 10  # particles of the whole chain; the cut particle (the upper half's last)
SPACING, MASS, GRAVITY = 0.1, 0.05, -9.81
DRAG = 0.5  # N, along x on the free end
INTERNAL_STEP = 1e-3


def chain_scenes(stiffness: float, damping: float = 0.0) -> dict[str, dict]:
    """The whole chain and its two halves as scene-file dicts, hanging at rest."""
    weight = MASS * -GRAVITY
    z = [0.0]
    for spring in range(N - 1):
        z.append(z[-1] - SPACING - weight * (N - 1 - spring) / stiffness)  # (what hangs below spring i)
    positions = [[0.0, 0.0, value] for value in z]

    def scene(first: int, last: int, masses, ports) -> dict:
        return {"particles": {"position": positions[first:last + 1], "mass": masses,
                              "pinned": [0] if first == 0 else []},
                "springs": {"pairs": [[i, i + 1] for i in range(last - first)], "stiffness": stiffness,
                            "rest_length": SPACING, "damping": damping},
                "gravity": [0, 0, GRAVITY], "ports": ports}

    end = {"name": "end", "particle": N - 1, "drive": "force"}
    return {
        "whole": scene(0, N - 1, MASS, [end]),
        "upper": scene(0, CUT, MASS, [{"name": "cut", "particle": CUT, "drive": "force"}]),
        "lower": scene(CUT, N - 1, [0.0] + [MASS] * (N - 1 - CUT),
                       [{"name": "top", "particle": 0, "drive": "motion"}, {**end, "particle": N - 1 - CUT}]),
    }


def slaves(stiffness: float, folder: Path, damping: float = 0.0) -> dict:
    """The three scenes as exported slave classes, in-process (the FMUs' code)."""
    classes = {}
    for name, data in chain_scenes(stiffness, damping).items():
        path = folder / f"{name}_{stiffness:g}_{damping:g}.json"
        path.write_text(json.dumps(data))
        classes[name] = scene_slave(name.capitalize(), path)
    return classes


def start(cls, **values):
    slave = cls(instance_name=cls.__name__)
    for name, value in values.items():
        slave.__dict__[name] = value
    slave.h = INTERNAL_STEP
    slave.setup_experiment(0.0, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert slave._refusal is None, slave._refusal
    return slave


def whole_run(classes, seconds: float, step: float) -> np.ndarray:
    """The free end's position after each step of the whole chain."""
    whole = start(classes["whole"], **{"end.fx": DRAG})
    rows = []
    for k in range(round(seconds / step)):
        assert whole.do_step(k * step, step), whole._refusal
        rows.append([whole.__dict__[f"end.{axis}"] for axis in "xyz"])
    return np.array(rows)


#: The lower half's output the cut particle is pulled with: the mean pull over the step (the default) or
#: the pull at its end (``--pull end``).
PULL = {"mean": "top.f{axis}", "end": "top.f{axis}_end"}


def joined_run(classes, seconds: float, step: float, pull: str = "mean") -> np.ndarray | None:
    """The free end's position after each step of the joined pair; None where a step was refused."""
    upper = start(classes["upper"])
    lower = start(classes["lower"], **{"end.fx": DRAG})
    rows = []
    for k in range(int(seconds / step + 1e-9)):
        motion = {f"top.{q}": upper.__dict__[f"cut.{q}"] for q in ("x", "y", "z", "vx", "vy", "vz")}
        forces = {f"cut.f{axis}": lower.__dict__[PULL[pull].format(axis=axis)] for axis in "xyz"}
        lower.__dict__.update(motion)
        upper.__dict__.update(forces)
        if not (upper.do_step(k * step, step) and lower.do_step(k * step, step)):
            return None
        rows.append([lower.__dict__[f"end.{axis}"] for axis in "xyz"])
    return np.array(rows)


def error(classes, step: float, reference: np.ndarray, pull: str = "mean") -> float:
    """The joined pair's largest distance from the whole chain (``reference``: the free end after every
    internal step), or inf where a step was refused or the state is not finite."""
    seconds = reference.shape[0] * INTERNAL_STEP
    joined = joined_run(classes, seconds, step, pull)
    if joined is None or not np.all(np.isfinite(joined)):
        return np.inf
    stride = round(step / INTERNAL_STEP)
    return float(np.abs(joined - reference[stride - 1::stride][:joined.shape[0]]).max())


def largest_stable_step(classes, reference: np.ndarray, pull: str = "mean") -> float:
    """The largest step, in whole ms, up to which every joined run stays within 10 times the whole chain's
    swing: steps of 1 ms times 2^j until the first that does not, then bisected (0 if 1 ms does not)."""
    swing = float(np.abs(reference[:, 0]).max())

    def stable(step):
        return error(classes, step, reference, pull) < 10 * swing
    low = 0.0
    for j in range(9):  # 1 ms .. 256 ms
        step = INTERNAL_STEP * 2**j
        if not stable(step):
            high = step
            break
        low = step
    else:
        return low
    while low and round((high - low) / INTERNAL_STEP) > 1:
        middle = INTERNAL_STEP * round((low + high) / 2 / INTERNAL_STEP)
        low, high = (middle, high) if stable(middle) else (low, middle)
    return low


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stiffness", type=float, nargs="+", default=[1e2, 1e3, 1e4, 1e5])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--damping", type=float, default=0.0, help="every spring's damping, N s/m")
    parser.add_argument("--pull", choices=tuple(PULL), default="mean")
    args = parser.parse_args(argv)
    logging.getLogger("stiffspring.fmu").setLevel(logging.CRITICAL)  # (the unstable runs' refusals)
    print(f"chain of {N} x {MASS} kg cut after particle {CUT}, {DRAG} N on its end, {args.seconds:g} s, h = "
          f"{INTERNAL_STEP:g} s, spring damping {args.damping:g} N s/m, the {args.pull} pull passed on")
    print(f"{'k [N/m]':>8} {'swing [m]':>10} {'largest stable step [s]':>24} {'sqrt(m/k) [s]':>14}  "
          "error at 2, 4, 8, 16 ms [m] (inf: refused)")
    with tempfile.TemporaryDirectory() as folder:
        for stiffness in args.stiffness:
            classes = slaves(stiffness, Path(folder), args.damping)
            reference = whole_run(classes, args.seconds, INTERNAL_STEP)
            swing = float(np.abs(reference[:, 0]).max())
            errors = [error(classes, step, reference, args.pull) for step in (2e-3, 4e-3, 8e-3, 16e-3)]
            largest = largest_stable_step(classes, reference, args.pull)
            print(f"{stiffness:8.0e} {swing:10.4f} {largest:24.3f} {np.sqrt(MASS / stiffness):14.4f}  "
                  + ", ".join(f"{e:.2e}" for e in errors))
    return 0


if __name__ == "__main__":
    sys.exit(main())

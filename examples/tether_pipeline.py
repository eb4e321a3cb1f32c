"""The tethered load in libcosim: a crane tip moves the top of a stiff tether and reads its pull back.

pipelines/OspSystemStructure_TetheredLoad.xml joins CraneTip's port ``tip`` to the exported
tether's motion port ``top`` by VariableGroupConnections over the OSP-IS descriptions beside the
FMUs (see docs/ports.md). The crane slews 0.5 rad over 4 s at a radius of 10 m and heaves 0.5 m;
the 10 m tether of stiff springs carries a 50 kg load. The run is compared with the same tether
simulated as one scene, its top prescribed on the crane's exact path at every internal step.

Usage: python build_fmu.py && python examples/tether_pipeline.py [--plot docs/tether_pipeline.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fmu_src.crane_tip import tip_motion  # noqa: E402
from integrator import MassSpringSystem, execute, load_scene, make_method  # noqa: E402
from integrator.model.ports import PortLedger, driven  # noqa: E402
from integrator.stepping.execute import plan_interval  # noqa: E402

NS = 10**9  # libcosim's time unit
STEP = 0.02  # the system structure's BaseStepSize
CRANE = dict(x0=0.0, y0=0.0, z0=0.0, radius=10.0, slew_angle=0.5, slew_time=4.0, heave=0.5, heave_period=6.0)
H_INTERNAL = 1e-3  # the tether's `h`, as the system structure sets it


def libcosim_run(t_end: float):
    """``(times, load positions, the tether's mean pull, the crane's impulse)`` after each step."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.WARNING)
    execution = CosimExecution.from_osp_config_file(str(ROOT / "pipelines" / "OspSystemStructure_TetheredLoad.xml"))
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    tether = execution.slave_index_from_instance_name("tether")
    crane = execution.slave_index_from_instance_name("crane")
    refs = {index: {v.name.decode(): v.reference for v in execution.slave_variables(index)} for index in (tether, crane)}
    rows = []
    for step in range(round(t_end / STEP)):
        if not execution.step(1):
            raise SystemExit("the simulation stopped: see the FMU's message above")
        rows.append([(step + 1) * STEP]
                    + observer.last_real_values(tether, [refs[tether][f"load.{a}"] for a in "xyz"])
                    + observer.last_real_values(tether, [refs[tether][f"top.f{a}"] for a in "xyz"])
                    + observer.last_real_values(crane, [refs[crane][f"impulse_{a}"] for a in "xyz"]))
    rows = np.array(rows)
    return rows[:, 0], rows[:, 1:4], rows[:, 4:7], rows[:, 7:10]


def one_scene(t_end: float, h: float = H_INTERNAL):
    """The tether alone, its top on the crane's exact path at every step of ``h``: ``(times, loads, pulls)``
    every STEP (the pull as the mean over each STEP)."""
    setup = load_scene(str(ROOT / "pipelines" / "tether.json"))
    system = MassSpringSystem(setup.scene)
    ledger = system.derived(PortLedger)
    state, method, dynamics = system.initial_state(setup.positions), make_method("implicit_euler"), system.bind()
    stride = round(STEP / h)
    times, loads, pulls, impulse = [], [], [], np.zeros(3)
    for k in range(round(t_end / h)):
        position, velocity = tip_motion(k * h, **CRANE)
        start = driven(system, state, [position], [velocity])
        state = execute(plan_interval(dynamics, start, method, h, h), dynamics, start, method, h).state
        impulse += h * ledger.reactions(start, state, h)[0][0]
        if (k + 1) % stride == 0:
            times.append((k + 1) * h)
            loads.append(state.x[-3:].copy())
            pulls.append(impulse / STEP)
            impulse = np.zeros(3)
    return np.array(times), np.array(loads), np.array(pulls)


def plot(path: Path, coupled, reference) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times, loads, pulls, _ = coupled
    ref_times, ref_loads, ref_pulls = reference
    figure, (top, side, force) = plt.subplots(1, 3, figsize=(14, 4.2))
    top.plot(ref_loads[:, 0], ref_loads[:, 1], color="0.6", lw=4, label="one scene, top prescribed")
    top.plot(loads[:, 0], loads[:, 1], color="C0", lw=1.2, label=f"libcosim, step {STEP:g} s")
    top.set(xlabel="x [m]", ylabel="y [m]", title="the load seen from above")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(fontsize=8)
    side.plot(ref_times, ref_loads[:, 2], color="0.6", lw=4)
    side.plot(times, loads[:, 2], color="C0", lw=1.2)
    side.set(xlabel="t [s]", ylabel="z [m]", title="the load's height")
    for axis, colour in zip(range(3), ("C0", "C1", "C2")):
        force.plot(ref_times, ref_pulls[:, axis], color="0.6", lw=4)
        force.plot(times, pulls[:, axis], color=colour, lw=1.2, label="xyz"[axis])
    force.set(xlabel="t [s]", ylabel="N", title="the tether's mean pull on the crane tip")
    force.legend(fontsize=8, title="libcosim (grey: one scene)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t-end", type=float, default=10.0)
    parser.add_argument("--plot", type=Path, help="write the figure of docs/ports.md here")
    args = parser.parse_args(argv)
    coupled = libcosim_run(args.t_end)
    reference = one_scene(args.t_end)
    times, loads, pulls, impulse = coupled
    print(f"{'t [s]':>6} {'load x':>9} {'load y':>9} {'load z':>9} {'pull z [N]':>11} {'reference':>10}")
    for row in range(24, len(times), 25):
        print(f"{times[row]:6.2f} {loads[row, 0]:9.4f} {loads[row, 1]:9.4f} {loads[row, 2]:9.4f} "
              f"{pulls[row, 2]:11.2f} {reference[2][row, 2]:10.2f}")
    print(f"largest distance of the load from the one-scene reference: "
          f"{np.abs(loads - reference[1]).max():.2e} m; of the mean pull: {np.abs(pulls - reference[2]).max():.3g} N")
    print(f"impulse the crane received: {impulse[-1].round(2).tolist()} N s; the tether gave "
          f"{(STEP * pulls.sum(axis=0)).round(2).tolist()} N s over the same steps (the crane reads each pull a step late)")
    if args.plot:
        plot(args.plot, coupled, reference)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

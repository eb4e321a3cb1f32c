"""Write the FMU-state fixtures of tests/data with the code of the checkout on PYTHONPATH.

``<Model>-state-v<N>.json`` is a serialized FMU state as the code of format version N wrote it;
``<Model>-state-v<N>-next.json`` is how that code continued it: the state restored into a fresh
instance, one step taken, every variable read. The tests restore each state with today's code and
ask for the same next step bit for bit. Run once per version, from a copy of that version's code::

    git archive aa96211^ | tar -x -C /tmp/v4      # the last commit that wrote version 4
    PYTHONPATH=/tmp/v4 STIFFSPRING_CACHE_DIR=/tmp/v4-cache python tests/data/write_state_fixtures.py tests/data

Versions 3 (``eeacde6^``), 4 (``aa96211^``), 5 (``1d6a481``), 6 (``5f175b2``, which added
MassSpring's ``solver_path_code``), 7 (the commit of issue 25 that added MassSpring's ``record``) and 8 (the
commit of issue 24 that added MassSpring's ``solve_memory``)
were written so. Version 2's states
(``4bda63d^``) came first, from other setups and without a continuation: that code's next step is
not today's to the bit (its MassSpring had no compiled path, and its kinetic energy came out 1 ulp
apart), so those states are checked against the library instead. Only the slave API every version
has is used.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fmu_src.drag_controller import DragController
from fmu_src.fmu_state import STATE_VERSION
from fmu_src.mass_spring import MassSpring
from fmu_src.particle_on_line import ParticleOnLine

SLAVES = {"ParticleOnLine": ParticleOnLine, "MassSpring": MassSpring, "DragController": DragController}
#: Per model: the start values, the start time and the steps before the state is taken; each state holds
#: something a fresh instance lacks (a controller's proposal and order, a start time other than 0).
SETUPS = {
    "ParticleOnLine": (dict(order=2, k=300.0, m=0.5, c=0.2, h=0.01, y0=0.4, vx0=1.0, fy=2.0,
                            method="extrapolated_euler", tolerance=1e-7), 0.0, [0.01, 0.01, 0.01]),
    "MassSpring": (dict(scene="chain:3", h=0.01, fx=1.0, method="sdirk2", tolerance=1e-6), 0.0, [0.05, 0.05]),
    "DragController": (dict(path="circle", speed=0.5, radius=0.5, kc=40.0), 0.5, [0.1, 0.1, 0.1]),
}
#: The fixed parameters a restoring instance must be initialized with (a state moves no scene or order).
FIXED = ("scene", "order")
#: The step the continuation takes.
NEXT_STEP = 0.01


def started(cls, values: dict, start_time: float):
    slave = cls(instance_name="fixture")
    for name, value in values.items():
        setattr(slave, name, value)
    slave.setup_experiment(start_time, None, None)
    slave.enter_initialization_mode()
    slave.exit_initialization_mode()
    assert slave._refusal is None, slave._refusal
    return slave


def state_blob(model: str) -> tuple[bytes, float]:
    """The serialized state after the model's setup, and the time it was taken at."""
    values, t, steps = SETUPS[model]
    slave = started(SLAVES[model], values, t)
    for step in steps:
        assert slave.do_step(t, step), slave.log_queue[-1].msg
        t += step
    return SLAVES[model]._fmu_state_to_bytes(slave._get_fmu_state()), t


def continuation(model: str, blob: bytes, t: float) -> dict:
    """``blob`` restored into a fresh instance (its fixed parameters set first), one step from ``t``."""
    variables = json.loads(blob)["variables"]
    slave = started(SLAVES[model], {name: variables[name] for name in FIXED if name in variables}, 0.0)
    slave._set_fmu_state(SLAVES[model]._fmu_state_from_bytes(blob))
    assert slave.do_step(t, NEXT_STEP), slave.log_queue[-1].msg
    return {"time": t, "step": NEXT_STEP, "variables": {var.name: var.getter() for var in slave.vars.values()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    folder = parser.parse_args().folder
    for model in SLAVES:
        blob, t = state_blob(model)
        name = f"{model}-state-v{STATE_VERSION}"
        (folder / f"{name}.json").write_bytes(blob + b"\n")
        (folder / f"{name}-next.json").write_text(json.dumps(continuation(model, blob, t)) + "\n")
        print(f"{name}.json, taken at t = {t!r} s")


if __name__ == "__main__":
    main()

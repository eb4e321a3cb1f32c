"""The dragged particle in libcosim: pipelines/OspSystemStructure.xml, 5 s, printed every 0.5 s.

DragController's cursor holds still at (1, 0.5) and pulls ParticleOnLine (order 2,
penalty k = 200 N/m) through a spring kc = 50 N/m with damping cc = 10 N s/m; the
particle settles where spring and penalty balance: x = 1, y = kc * 0.5 / (kc + k) = 0.1.

Usage: python build_fmu.py && python examples/dragged_particle.py
"""

from __future__ import annotations

from pathlib import Path

from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver

ROOT = Path(__file__).resolve().parents[1]
NS = 10**9  # libcosim's time unit


def main() -> int:
    log_output_level(CosimLogLevel.WARNING)
    execution = CosimExecution.from_osp_config_file(str(ROOT / "pipelines" / "OspSystemStructure.xml"))
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    particle = execution.slave_index_from_instance_name("particle")
    cursor = execution.slave_index_from_instance_name("cursor")
    refs = {index: {v.name.decode(): v.reference for v in execution.slave_variables(index)} for index in (particle, cursor)}
    print(f"{'t [s]':>6} {'x [m]':>10} {'y [m]':>10} {'fx [N]':>10} {'fy [N]':>10}")
    for tenth in range(1, 11):
        if not execution.simulate_until(tenth * NS // 2):
            print("the simulation stopped: see the FMU's message above")
            return 1
        x, y = observer.last_real_values(particle, [refs[particle]["x"], refs[particle]["y"]])
        fx, fy = observer.last_real_values(cursor, [refs[cursor]["fx"], refs[cursor]["fy"]])
        print(f"{tenth / 2:6.1f} {x:10.6f} {y:10.6f} {fx:10.4f} {fy:10.4f}")
    print("expected equilibrium: x = 1, y = 0.1")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

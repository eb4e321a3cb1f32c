"""Co-simulation helpers for the tests: the dragged-particle pipeline in libcosim and in a
tiny explicit master loop over fmpy's FMU2Slave, with the same coupling scheme."""

from __future__ import annotations

import numpy as np

from tests.fmu_driver import Driven

NS = 10**9  # libcosim counts time in integer nanoseconds

PARTICLE = dict(order=2, k=200.0, h=1e-3, x0=0.3, y0=0.2)
CURSOR = dict(kc=50.0, cc=10.0, target_x=1.0, target_y=0.5)
CONNECTIONS = [("particle", name, "cursor", name) for name in ("x", "y", "vx", "vy")] + [
    ("cursor", name, "particle", name) for name in ("fx", "fy")
]
RECORDED = {"particle": ("x", "y", "vx", "vy"), "cursor": ("fx", "fy")}


def equilibrium(particle=PARTICLE, cursor=CURSOR):
    """Where spring and penalty balance: kc (tx - x) = 0, kc (ty - y) = k y."""
    kc, k = cursor["kc"], particle["k"]
    return cursor["target_x"], kc * cursor["target_y"] / (kc + k)


def set_initial(execution, index, references, values):
    for name, value in values.items():
        if isinstance(value, str):
            ok = execution.string_initial_value(index, references[name], value)
        elif isinstance(value, int):
            ok = execution.integer_initial_value(index, references[name], value)
        else:
            ok = execution.real_initial_value(index, references[name], float(value))
        assert ok, f"libcosim refused the initial value {name} = {value!r}"


def references(execution, index):
    return {v.name.decode(): v.reference for v in execution.slave_variables(index)}


def libcosim_execution(fmu_dir, particle=PARTICLE, cursor=CURSOR, *, step=0.01):
    """The pipeline built by hand with libcosimpy; returns (execution, indices, references)."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimSlave import CosimLocalSlave

    execution = CosimExecution.from_step_size(step_size=round(step * NS))
    indices = {
        "particle": execution.add_local_slave(CosimLocalSlave(fmu_path=str(fmu_dir / "ParticleOnLine.fmu"), instance_name="particle")),
        "cursor": execution.add_local_slave(CosimLocalSlave(fmu_path=str(fmu_dir / "DragController.fmu"), instance_name="cursor")),
    }
    refs = {name: references(execution, index) for name, index in indices.items()}
    for source, output, target, input_ in CONNECTIONS:
        status = execution.connect_real_variables(indices[source], refs[source][output], indices[target], refs[target][input_])
        assert status == 0, f"libcosim could not connect {source}.{output} -> {target}.{input_}"
    set_initial(execution, indices["particle"], refs["particle"], particle)
    set_initial(execution, indices["cursor"], refs["cursor"], cursor)
    return execution, indices, refs


def record_libcosim(execution, *, steps, indices=None):
    """Step ``execution`` one communication step at a time; the recorded values after each step."""
    from libcosimpy.CosimObserver import CosimObserver

    if indices is None:
        indices = {name: execution.slave_index_from_instance_name(name) for name in RECORDED}
    refs = {name: references(execution, index) for name, index in indices.items()}
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    rows = []
    for _ in range(steps):
        assert execution.step(1), "libcosim step failed"
        row = []
        for name, variables in RECORDED.items():
            row += observer.last_real_values(indices[name], [refs[name][v] for v in variables])
        rows.append(row)
    return np.array(rows)


class InInitializationMode(Driven):
    """An instance left in initialization mode with its start values (``finish`` exits it)."""

    def initialize(self, start_values=None, start_time=0.0):
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        for name, value in (start_values or {}).items():
            self.set(name, value)
        self.time = start_time

    def finish(self):
        self.fmu.exitInitializationMode()


def record_fmpy_master(particle_unzipped, cursor_unzipped, particle=PARTICLE, cursor=CURSOR, *, step=0.01, steps):
    """The same pipeline stepped by a tiny master over FMU2Slave, coupled like libcosim's
    fixed-step algorithm. Initialization as its ``initialize``: in initialization mode, as
    many rounds as there are FMUs of {set what the last round passed on, read every
    output, pass each to its connected input}, then exit initialization. Then repeat
    {pass every output to its connected input (all read before any is set), step every
    FMU}. Like libcosim, time is an integer count of nanoseconds and each step goes from
    t_k to t_(k+1), both converted to seconds, so the step sizes carry the same round-off."""
    fmus = {
        "particle": InInitializationMode(particle_unzipped, instance_name="particle", start_values=particle),
        "cursor": InInitializationMode(cursor_unzipped, instance_name="cursor", start_values=cursor),
    }
    try:
        passed = []
        for _ in fmus:
            for target, input_, value in passed:
                fmus[target].set(input_, value)
            passed = [(target, input_, fmus[source].get(output)) for source, output, target, input_ in CONNECTIONS]
        for fmu in fmus.values():
            fmu.finish()
        rows = []
        step_ns = round(step * NS)
        for k in range(steps):
            transfers = [(target, input_, fmus[source].get(output)) for source, output, target, input_ in CONNECTIONS]
            for target, input_, value in transfers:
                fmus[target].set(input_, value)
            for fmu in fmus.values():
                assert fmu.step_to((k + 1) * step_ns / NS), fmu.refusals
            rows.append([fmus[name].get(v) for name, variables in RECORDED.items() for v in variables])
        return np.array(rows)
    finally:
        for fmu in fmus.values():
            fmu.close()

"""FMU state through fmpy's FMU2Slave: snapshots continue bit for bit, bad blobs change nothing,
fmi2Reset gives a fresh instance."""

from __future__ import annotations

import json
import pickle

import pytest
from fmpy import read_model_description

from stiffspring.fmu_host import FMI_ERROR
from tests.fmu_driver import Driven

STEPS = [0.01] * 4 + [0.003, 0.02]

SETUPS = {
    "order1-implicit": dict(k=2e3, h=1e-3, y0=1.0, fy=5.0),
    "order1-explicit": dict(k=2e3, h=5e-4, y0=1.0, fx=1.0, method="explicit_euler"),
    "order2-implicit": dict(order=2, k=300.0, m=0.5, c=0.2, h=2e-3, y0=0.4, vx0=1.0, fy=2.0),
    "order2-newton": dict(order=2, k=300.0, m=0.5, h=2e-3, y0=0.4, method="implicit_euler_newton"),
    "order2-symplectic": dict(order=2, k=300.0, h=2e-3, y0=0.4, method="symplectic_euler"),
    # the adaptive controller's proposed step is part of the state
    "order1-adaptive-sdirk2": dict(k=2e3, h=0.0, y0=1.0, fy=5.0, method="sdirk2", tolerance=1e-7),
    "order2-adaptive-implicit": dict(order=2, k=300.0, m=0.5, h=0.0, y0=0.4, method="implicit_euler", tolerance=1e-6),
    "order2-bdf2": dict(order=2, k=300.0, m=0.5, h=2e-3, y0=0.4, method="bdf2"),
    # the extrapolation's proposed order and the PI controller's error memory are part of it too
    "order1-adaptive-extrapolated": dict(k=2e3, h=0.0, y0=1.0, fy=5.0, method="extrapolated_euler", tolerance=1e-8),
    "order2-adaptive-extrapolated": dict(order=2, k=300.0, m=0.5, h=0.0, y0=0.4, method="extrapolated_euler",
                                         tolerance=1e-7),
    "order2-adaptive-rosenbrock": dict(order=2, k=300.0, m=0.5, c=0.2, h=0.0, y0=0.4, method="rosenbrock",
                                       tolerance=1e-6),
    "order2-extrapolated": dict(order=2, k=300.0, m=0.5, h=2e-3, y0=0.4, method="extrapolated_euler"),
}


def test_model_description_declares_state_capabilities(particle_fmu):
    cosim = read_model_description(str(particle_fmu)).coSimulation
    assert cosim.canGetAndSetFMUstate and cosim.canSerializeFMUstate


def prepared(unzipdir, setup, name="original"):
    """An instance run a few steps, with tunable parameters changed before the snapshot."""
    fmu = Driven(unzipdir, instance_name=name, start_values=SETUPS[setup])
    fmu.run([0.01, 0.01])
    fmu.set("k", 2.5 * SETUPS[setup]["k"])
    fmu.set("h", SETUPS[setup]["h"] / 2)
    fmu.set("fy", -3.0)
    return fmu


@pytest.mark.parametrize("setup", SETUPS)
def test_restored_state_continues_bit_for_bit_in_the_same_instance(particle_unzipped, setup):
    fmu = prepared(particle_unzipped, setup)
    try:
        state, t = fmu.fmu.getFMUstate(), fmu.time
        reference = fmu.run(STEPS)
        fmu.set("k", 1.0)  # disturb: the restore must bring back the parameters too
        fmu.set("method", "explicit_euler")
        fmu.fmu.setFMUstate(state)
        fmu.time = t
        assert fmu.run(STEPS) == reference
        fmu.fmu.freeFMUstate(state)
    finally:
        fmu.close()


@pytest.mark.parametrize("setup", SETUPS)
def test_serialized_state_continues_bit_for_bit_in_a_fresh_instance(particle_unzipped, setup):
    original = prepared(particle_unzipped, setup)
    fresh = Driven(particle_unzipped, instance_name="fresh")
    try:
        blob, t = original.serialized_state(), original.time
        reference = original.run(STEPS)

        fresh.restore_serialized(blob, t)
        assert fresh.refusals == []
        assert fresh.run(STEPS) == reference
    finally:
        original.close()
        fresh.close()


def serialized(unzipdir) -> bytes:
    fmu = prepared(unzipdir, "order2-implicit", name="source")
    try:
        return fmu.serialized_state()
    finally:
        fmu.close()


def edited(blob: bytes, edit) -> bytes:
    state = json.loads(blob)
    edit(state)
    return json.dumps(state).encode()


BAD_BLOBS = {
    "truncated": lambda b: b[: len(b) // 2],
    "empty": lambda b: b"",
    "random bytes": lambda b: bytes(range(256)) * 3,
    "pickle": lambda b: pickle.dumps({"format": "stiffspring-fmu-state"}),
    "foreign json": lambda b: b'{"hello": "world"}',
    "json array": lambda b: b"[1, 2, 3]",
    "newer version": lambda b: edited(b, lambda s: s.update(version=99)),
    "other model": lambda b: edited(b, lambda s: s.update(model="DragController")),
    "string for a real": lambda b: edited(b, lambda s: s["variables"].update(k="1000")),
    "float for an integer": lambda b: edited(b, lambda s: s["variables"].update(substeps=1.5)),
    "missing variable": lambda b: edited(b, lambda s: s["variables"].pop("y")),
    "unknown variable": lambda b: edited(b, lambda s: s["variables"].update(z=1.0)),
    "short position array": lambda b: edited(b, lambda s: s["internal"]["state"].update(x=[0.0])),
    "bad order": lambda b: edited(b, lambda s: s["internal"].update(order=7)),
    "oversized": lambda b: b" " * ((1 << 28) + 1),
    # issue 26: these were 'internal error' (RecursionError, OverflowError)
    "nested 100 000 deep": lambda b: b"[" * 100_000 + b"]" * 100_000,
    "400-digit integer for a real": lambda b: edited(b, lambda s: s["variables"].update(k=10**400)),
}


@pytest.mark.parametrize("corruption", BAD_BLOBS)
def test_a_bad_blob_is_refused_and_leaves_the_instance_as_it_was(particle_unzipped, corruption):
    blob = BAD_BLOBS[corruption](serialized(particle_unzipped))
    target = Driven(particle_unzipped, instance_name="target", start_values=dict(k=50.0, y0=1.0))
    twin = Driven(particle_unzipped, instance_name="twin", start_values=dict(k=50.0, y0=1.0))
    try:
        target.run([0.01, 0.01])
        twin.run([0.01, 0.01])
        assert target.status(target.restore_serialized, blob, target.time) == FMI_ERROR
        assert any("FMU state not restored, the instance is unchanged" in e for e in target.errors), target.errors
        assert target.run(STEPS) == twin.run(STEPS)
    finally:
        target.close()
        twin.close()


def test_reset_returns_the_instance_to_a_fresh_one(particle_unzipped):
    start = dict(order=2, k=400.0, h=1e-3, y0=0.3, fy=1.0)
    used = Driven(particle_unzipped, instance_name="used", start_values=dict(start, k=9.0, method="explicit_euler"))
    fresh = Driven(particle_unzipped, instance_name="fresh", start_values=start)
    try:
        used.run([0.05] * 3)
        used.reset(start_values=start)
        assert used.run(STEPS) == fresh.run(STEPS)
    finally:
        used.close()
        fresh.close()


def test_reset_restores_default_parameters(particle_unzipped):
    fmu = Driven(particle_unzipped, start_values=dict(k=7.0, method="explicit_euler"))
    try:
        fmu.reset()
        assert (fmu.get("k"), fmu.get("method")) == (1000.0, "implicit_euler")
    finally:
        fmu.close()


def mass_spring_blob(unzipdir, edit) -> bytes:
    source = Driven(unzipdir, instance_name="source", start_values={"scene": "chain:5"})
    try:
        assert source.step(0.01), source.refusals
        return edited(source.serialized_state(), edit)
    finally:
        source.close()


@pytest.mark.parametrize("entries, said", [
    (1_000, "holds 1000 numbers, more than the 15 degrees of freedom"),
    # (issue 26: a 65-million-entry warm start was parsed, 77 s and 3.7 GB, before anything was checked)
    (2_000_000, "is larger than a state of this instance's scene can be"),
])
def test_a_state_holding_more_numbers_than_its_scene_is_refused(mass_spring_unzipped, entries, said):
    blob = mass_spring_blob(mass_spring_unzipped, lambda s: s["internal"].update(warm_start=[0.0] * entries))
    target = Driven(mass_spring_unzipped, instance_name="target", start_values={"scene": "chain:5"})
    try:
        assert target.status(target.restore_serialized, blob, 0.0) == FMI_ERROR
        assert any("FMU state not restored" in e and said in e for e in target.errors), target.errors
    finally:
        target.close()

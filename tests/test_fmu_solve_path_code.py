"""MassSpring's ``solver_path_code``: the Integer twin of the String output ``solver_path``, for hosts
that record no String (fmpy's ``simulate_fmu``). The codes are a published table: fixed numbers,
one per solve path, plus 100 for the definite spring Jacobian."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fmpy import simulate_fmu

import integrator as lib
from fmu_src.mass_spring import (DEFINITE_JACOBIAN_CODE, DEFINITE_JACOBIAN_SUFFIX, SOLVE_PATH_CODES, MassSpring,
                                 solve_path_code, solver_path_of_code)
from tests.fmu_driver import Driven
from tests.helpers import initialized

DATA = Path(__file__).resolve().parent / "data"

#: The codes as published (docs/scenes.md): hosts' scripts compare against these numbers, so a
#: change here is a change of the FMU's interface, never a renumbering.
PUBLISHED = {
    "none": 0, "closed_form": 1, "lti_power": 2, "explicit": 3, "at_rest": 4, "dense": 5, "banded": 6,
    "sparse_lu": 7, "factorized_once": 8, "cg": 9, "cg_amg": 10, "cg_then_sparse_lu": 11,
    "cg_amg_then_sparse_lu": 12, "compiled_dense": 13, "compiled_banded": 14, "compiled_block_tridiagonal": 15,
    "compiled_cg": 16, "compiled_explicit": 17,
}

REPORTED = [path.value for path in lib.SolvePath]
ALL_VALUES = ["none", *REPORTED, *(path + DEFINITE_JACOBIAN_SUFFIX for path in REPORTED)]


def test_the_published_codes_keep_their_numbers():
    assert {path: code for path, code in SOLVE_PATH_CODES.items() if path in PUBLISHED} == PUBLISHED


def test_every_solve_path_the_library_reports_has_a_code():
    assert set(REPORTED) <= set(SOLVE_PATH_CODES)


def test_no_two_paths_share_a_code():
    codes = list(SOLVE_PATH_CODES.values())
    assert len(set(codes)) == len(codes) and all(0 <= code < DEFINITE_JACOBIAN_CODE for code in codes)


@pytest.mark.parametrize("value", ALL_VALUES)
def test_a_code_decodes_to_its_solver_path(value):
    assert solver_path_of_code(solve_path_code(value)) == value


@pytest.mark.parametrize("code", [-1, 18, 99, 100, 200, 213])
def test_a_code_that_stands_for_no_path_is_refused_by_name(code):
    with pytest.raises(ValueError, match=f"`solver_path_code` = {code}"):
        solver_path_of_code(code)


def started(**values) -> MassSpring:
    return initialized(MassSpring, instance_name="codes", **values)


def test_before_the_first_step_the_code_is_that_of_none():
    assert started(scene="chain:3").solver_path_code == SOLVE_PATH_CODES["none"] == 0


#: Scenes on different paths, with and without the definite Jacobian (from test_fmu_mass_spring's table).
SCENES = [("particle_on_line", 1e-3, "closed_form"), ("chain:10", 1e-3, "compiled_block_tridiagonal"),
          ("cloth:4", 1e-2, "compiled_dense"), ("cloth:20", 1 / 60, "compiled_cg_definite_jacobian")]


@pytest.mark.parametrize("scene, h, path", SCENES)
def test_fmpy_results_carry_the_code_of_the_string_output(mass_spring_unzipped, fmu_dir, scene, h, path):
    """fmpy's results drop ``solver_path`` and keep ``solver_path_code``; each row's code decodes to what the
    String output reads at that step (read through FMU2Slave, which fmpy's results cannot)."""
    values = dict(scene=scene, h=h, fy=0.5)
    result = simulate_fmu(str(fmu_dir / "MassSpring.fmu"), stop_time=0.04, output_interval=0.02,
                          start_values=values)
    assert "solver_path" not in result.dtype.names
    fmu = Driven(mass_spring_unzipped, start_values=values)
    try:
        strings = [fmu.get("solver_path")] + [fmu.step(0.02) and fmu.get("solver_path") for _ in range(2)]
    finally:
        fmu.close()
    assert [solver_path_of_code(int(code)) for code in result["solver_path_code"]] == strings == ["none", path, path]


def test_a_state_written_before_the_code_restores_the_code_of_its_path():
    blob = (DATA / "MassSpring-state-v5.json").read_bytes().strip()
    path = json.loads(blob)["variables"]["solver_path"]
    slave = started(scene="chain:3")
    slave._set_fmu_state(MassSpring._fmu_state_from_bytes(blob))
    assert slave._restore_refused is None, slave._restore_refused
    assert slave.solver_path == path and slave.solver_path_code == solve_path_code(path) != 0


def test_none_takes_no_definite_jacobian():
    with pytest.raises(KeyError):
        solve_path_code("none" + DEFINITE_JACOBIAN_SUFFIX)


@pytest.mark.parametrize("variables", [{"solver_path_code": 14}, {"solver_path": "gauss_seidel"},
                                       {"solver_path": "none" + DEFINITE_JACOBIAN_SUFFIX},
                                       {"solver_path": "cg_definite_jacobian", "solver_path_code": 9}])
def test_a_state_whose_code_is_not_its_paths_is_refused_and_changes_nothing(variables):
    source = started(scene="chain:3")
    assert source.do_step(0.0, 0.02)
    state = source._get_fmu_state()
    state["variables"].update(variables)
    target, twin = started(scene="chain:3"), started(scene="chain:3")
    target._set_fmu_state(state)
    assert "solver_path" in target._restore_refused and "the instance is unchanged" in target._restore_refused
    assert target._get_fmu_state() == twin._get_fmu_state()

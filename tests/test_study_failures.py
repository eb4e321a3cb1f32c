"""A study's failures visible (issue 25, points 3 and 5): values the FMU refuses are refused before any
run, a study whose every run failed exits non-zero saying why, failed runs have no summaries, warnings are
recorded with their run, the per-run timeout is settable and named, an older database still opens."""

from __future__ import annotations

import csv
import math
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from stiffspring import study
from stiffspring.spec import DEFAULT_TIMEOUT

PARTICLE_LAYOUT = """
fmu = "{fmu}"
stop_time = {stop_time}
step = 0.01
{fixed}
[sweep.grid]
{grid}
[input]
fy = 1000.0
[summary]
constraint_error = ["max", "final"]
"""

MASS_SPRING_LAYOUT = """
fmu = "{fmu}"
stop_time = 0.05
step = 0.01
[start_values]
{fixed}
[sweep.grid]
{grid}
[summary]
max_strain = ["max"]
"""


def write_spec(tmp_path, layout, name="spec.toml", **fields) -> Path:
    text = layout
    for field, value in fields.items():  # not str.format: TOML inline tables have braces
        text = text.replace("{" + field + "}", str(value))
    path = tmp_path / name
    path.write_text(text)
    return path


def particle_spec(tmp_path, fmu, *, grid, fixed="[start_values]\norder = 1", stop_time=1.0, name="spec.toml"):
    return write_spec(tmp_path, PARTICLE_LAYOUT, name=name, fmu=fmu, grid=grid, fixed=fixed, stop_time=stop_time)


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "stiffspring.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def stored_count(db) -> int:
    if not Path(db).exists():
        return 0
    with sqlite3.connect(str(db)) as connection:
        tables = {name for (name,) in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        return connection.execute("SELECT COUNT(*) FROM results").fetchone()[0] if "results" in tables else 0


@pytest.fixture(scope="session")
def mass_spring_fmu(fmu_dir) -> Path:
    return fmu_dir / "MassSpring.fmu"


# -- values the FMU refuses, before any run --------------------------------------------------

def test_a_misspelt_fixed_scene_is_refused_before_any_run_naming_the_variable_and_the_value(tmp_path,
                                                                                           mass_spring_fmu):
    spec = write_spec(tmp_path, MASS_SPRING_LAYOUT, fmu=mass_spring_fmu, fixed='scene = "chian:5"',
                      grid="k = [100.0, 1000.0]")
    db = tmp_path / "misspelt.sqlite"
    completed = cli("study", "run", spec, "--db", db, "--no-progress")
    assert completed.returncode == 2 and "Traceback" not in completed.stderr
    assert "`start_values.scene` = 'chian:5'" in completed.stderr, completed.stderr
    assert stored_count(db) == 0


def test_a_misspelt_value_of_a_swept_scene_is_refused_naming_it(tmp_path, mass_spring_fmu):
    spec = write_spec(tmp_path, MASS_SPRING_LAYOUT, fmu=mass_spring_fmu, fixed="k = 100.0",
                      grid='scene = ["chain:3", "chian:3"]')
    db = tmp_path / "misspelt-swept.sqlite"
    completed = cli("study", "run", spec, "--db", db, "--no-progress")
    assert completed.returncode == 2
    assert "`sweep: scene` = 'chian:3'" in completed.stderr, completed.stderr
    assert stored_count(db) == 0


def test_a_string_refused_only_with_some_other_values_is_left_to_the_runs(tmp_path, particle_fmu):
    # symplectic_euler needs order = 2: refused at order 1, accepted at order 2 (swept beside it)
    spec = particle_spec(tmp_path, particle_fmu, fixed="", stop_time=0.1,
                         grid='order = [1, 2]\nmethod = ["implicit_euler", "symplectic_euler"]')
    report = study.run_study(spec, tmp_path / "combination.sqlite", workers=1, progress=False)
    assert (report.computed, report.failed) == (4, 1)


# -- exit status and summary ---------------------------------------------------------------------

def test_a_study_whose_every_run_fails_exits_non_zero(tmp_path, particle_fmu):
    spec = particle_spec(tmp_path, particle_fmu, fixed='[start_values]\norder = 1\nmethod = "explicit_euler"',
                         grid="k = [1e4, 1e6]")  # h k = 10 and 1000 > 2: every step refused
    completed = cli("study", "run", spec, "--db", tmp_path / "all-failed.sqlite", "--no-progress")
    assert completed.returncode == 1, completed.stderr


def test_a_study_whose_every_run_fails_says_how_many_and_why(tmp_path, particle_fmu):
    spec = particle_spec(tmp_path, particle_fmu, fixed='[start_values]\norder = 1\nmethod = "explicit_euler"',
                         grid="k = [1e4, 1e6]")
    completed = cli("study", "run", spec, "--db", tmp_path / "all-failed.sqlite", "--no-progress")
    assert "every run failed" in completed.stderr and "2 of 2 runs failed (failed: 2)" in completed.stderr
    assert "h*k = 10 exceeds" in completed.stderr and "h*k = 1000 exceeds" in completed.stderr


def test_a_study_where_some_runs_fail_exits_zero_and_says_how_many(tmp_path, particle_fmu):
    spec = particle_spec(tmp_path, particle_fmu, grid='k = [1e2, 1e4]\nmethod = ["implicit_euler", "explicit_euler"]')
    completed = cli("study", "run", spec, "--db", tmp_path / "some-failed.sqlite", "--no-progress")
    assert completed.returncode == 0, completed.stderr
    assert "1 of 4 runs failed (failed: 1)" in completed.stderr and "every run" not in completed.stderr


# -- failed runs have no summaries -------------------------------------------------------------

@pytest.fixture(scope="module")
def failing_study(tmp_path_factory, fmu_dir):
    """ParticleOnLine at k = 1e2 and 1e4 with both Eulers: explicit Euler at k = 1e4 fails (h k = 10)."""
    tmp = tmp_path_factory.mktemp("failing")
    spec = particle_spec(tmp, fmu_dir / "ParticleOnLine.fmu",
                         grid='k = [1e2, 1e4]\nmethod = ["implicit_euler", "explicit_euler"]')
    db = tmp / "failing.sqlite"
    study.run_study(spec, db, workers=2, progress=False)
    return db


def test_a_failed_runs_summaries_are_null_in_sqlite(failing_study):
    with sqlite3.connect(str(failing_study)) as connection:
        rows = connection.execute("SELECT json_extract(summaries, '$.constraint_error_max'), "
                                  "json_extract(summaries, '$.constraint_error_final') FROM results "
                                  "WHERE status = 'failed'").fetchall()
    assert rows == [(None, None)]


def test_a_failed_runs_summaries_are_blank_in_the_csv(failing_study, tmp_path):
    out = tmp_path / "failing.csv"
    study.export_csv(failing_study, out)
    with open(out, newline="") as handle:
        failed = [row for row in csv.DictReader(handle) if row["status"] == "failed"]
    assert [(row["constraint_error_max"], row["constraint_error_final"]) for row in failed] == [("", "")]


def test_a_failed_runs_summaries_are_nan_in_the_frame(failing_study):
    frame = study.results_frame(failing_study)
    failed = frame[frame["status"] == "failed"]
    assert len(failed) == 1 and failed["constraint_error_max"].isna().all()
    assert frame[frame["status"] == "ok"]["constraint_error_max"].notna().all()


# -- warnings ------------------------------------------------------------------------------------------

#: ``stiffspring`` run from a script whose every process (the coordinator and its spawned workers, which
#: re-import the script as their main module) has numpy overflow in each communication step, as a stiff
#: run's arithmetic had (the FMUs themselves now avoid it, so it is made here): a real RuntimeWarning from
#: numpy inside the worker, around the real FMU's step.
OVERFLOWING_STUDY = """
import sys
import numpy as np
sys.path.insert(0, {checkout!r})
from stiffspring import fmu_host

_step_to = fmu_host.HostedFMU.step_to


def step_to(self, time):
    np.float64(1e300) * np.float64(1e300)  # RuntimeWarning: overflow encountered in scalar multiply
    return _step_to(self, time)


fmu_host.HostedFMU.step_to = step_to

if __name__ == "__main__":
    from stiffspring.cli import main

    raise SystemExit(main())
"""


@pytest.fixture(scope="module")
def overflowing_study(tmp_path_factory, fmu_dir):
    tmp = tmp_path_factory.mktemp("overflow")
    spec = particle_spec(tmp, fmu_dir / "ParticleOnLine.fmu", grid="k = [1e2, 1e3]", stop_time=0.1)
    script = tmp / "overflowing.py"
    script.write_text(OVERFLOWING_STUDY.format(checkout=str(Path(__file__).resolve().parents[1])))
    db = tmp / "overflow.sqlite"
    completed = subprocess.run([sys.executable, str(script), "study", "run", spec, "--db", db, "--workers", "2",
                                "--no-progress"], capture_output=True, text=True, timeout=300)
    return db, completed


def test_a_workers_numpy_warnings_are_recorded_with_its_run(overflowing_study):
    db, completed = overflowing_study
    records = study.results(db)
    assert len(records) == 2, completed.stderr
    # once per communication step: 10 steps of 0.01 s
    assert all("RuntimeWarning: overflow encountered in scalar multiply" in r["warnings"] and r["warnings"].endswith(
        " x10") for r in records), records


def test_a_workers_numpy_warnings_are_not_printed(overflowing_study):
    _, completed = overflowing_study
    assert completed.returncode == 0 and "RuntimeWarning" not in completed.stderr, completed.stderr


def older_database(db: Path) -> None:
    """``db`` as a study of the first release wrote it: its results table without the ``warnings`` column."""
    with sqlite3.connect(str(db)) as connection:
        connection.executescript("""
            CREATE TABLE old (point_key TEXT PRIMARY KEY, params TEXT NOT NULL, status TEXT NOT NULL,
                              message TEXT NOT NULL, run_time REAL, stopped_at REAL, summaries TEXT NOT NULL,
                              finished_at REAL NOT NULL);
            INSERT INTO old SELECT point_key, params, status, message, run_time, stopped_at, summaries, finished_at
                FROM results;
            DROP TABLE results;
            ALTER TABLE old RENAME TO results;""")


def test_a_database_without_the_warnings_column_is_read_without_being_changed(failing_study, tmp_path):
    db = tmp_path / "older.sqlite"
    db.write_bytes(failing_study.read_bytes())
    older_database(db)
    before = db.read_bytes()
    assert [r["warnings"] for r in study.results(db)] == [""] * 4
    assert study.study_status(db)["done"] == 4 and db.read_bytes() == before


def test_a_study_run_on_a_database_without_the_warnings_column_adds_it(tmp_path, particle_fmu):
    spec = particle_spec(tmp_path, particle_fmu, grid="k = [1e2]", stop_time=0.1)
    db = tmp_path / "older-run.sqlite"
    study.run_study(spec, db, workers=1, progress=False)
    older_database(db)
    report = study.run_study(spec, db, workers=1, progress=False, retry_failed=True)
    assert report.already_done == 1
    with sqlite3.connect(str(db)) as connection:
        assert "warnings" in {row[1] for row in connection.execute("PRAGMA table_info(results)")}


# -- the per-run timeout ----------------------------------------------------------------------------

def test_the_cli_timeout_stops_a_run_and_is_named_in_its_message(tmp_path, particle_fmu):
    spec = particle_spec(tmp_path, particle_fmu, grid="k = [1e2]", stop_time=1e6)  # the spec's default timeout
    db = tmp_path / "timeout.sqlite"
    completed = cli("study", "run", spec, "--db", db, "--no-progress", "--timeout", "0.5")
    [record] = study.results(db)
    assert record["status"] == "timeout" and "timeout 0.5 s per run" in record["message"], completed.stderr


def test_a_timeout_that_is_not_positive_is_refused_naming_the_option(tmp_path, particle_fmu):
    spec = particle_spec(tmp_path, particle_fmu, grid="k = [1e2]")
    completed = cli("study", "run", spec, "--db", tmp_path / "zero.sqlite", "--no-progress", "--timeout", "0")
    assert completed.returncode == 2 and "`--timeout` must be > 0, got 0.0" in completed.stderr


def test_the_default_timeout_is_in_the_docs_and_the_help():
    docs = (Path(__file__).resolve().parents[1] / "docs" / "studies.md").read_text()
    assert f"{DEFAULT_TIMEOUT:g} s" in docs
    assert f"else {DEFAULT_TIMEOUT:g})" in " ".join(cli("study", "run", "--help").stdout.split())


# -- help ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("action", ["status", "export", "plot"])
def test_the_db_option_has_help_text(action):
    completed = cli("study", action, "--help")
    assert "results database" in completed.stdout


def test_summaries_of_ok_runs_stay_numbers(failing_study):
    ok = [r for r in study.results(failing_study) if r["status"] == "ok"]
    assert len(ok) == 3 and all(math.isfinite(r["constraint_error_max"]) for r in ok)

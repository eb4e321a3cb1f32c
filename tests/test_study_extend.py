"""Extending a stored study (issue 25, point 5): a spec that only adds points runs only them and keeps
every stored result; a spec that changes anything else is refused saying what differs."""

from __future__ import annotations

import shutil
import sqlite3
import zipfile
from pathlib import Path

import pytest

from stiffspring import study
from stiffspring.store import StudyMismatch

LAYOUT = """
fmu = "{fmu}"
stop_time = 0.2
step = 0.01
{timeout}
[start_values]
order = {order}
[sweep.grid]
k = [{ks}]
method = ["implicit_euler", "explicit_euler"]
[input]
fy = 1000.0
[summary]
constraint_error = ["max"]
"""


def spec(tmp_path, fmu, *, ks="1e2, 1e4", order=1, timeout="", name="spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(LAYOUT.replace("{fmu}", str(fmu)).replace("{ks}", ks).replace("{order}", str(order))
                    .replace("{timeout}", timeout))
    return path


def finished_at(db) -> dict:
    return {r["point_key"]: r["finished_at"] for r in study.results(db)}


@pytest.fixture(scope="module")
def extended(tmp_path_factory, fmu_dir):
    """A study of k = 1e2, 1e4 (4 points), then the same spec with k = 1e6 added (2 more)."""
    tmp = tmp_path_factory.mktemp("extend")
    fmu = fmu_dir / "ParticleOnLine.fmu"
    db = tmp / "extend.sqlite"
    study.run_study(spec(tmp, fmu), db, workers=2, progress=False)
    before = finished_at(db)
    report = study.run_study(spec(tmp, fmu, ks="1e2, 1e4, 1e6", name="wider.toml"), db, workers=2, progress=False)
    return db, before, report


def test_an_extended_grid_runs_only_the_new_points(extended):
    _, _, report = extended
    assert (report.added, report.already_done, report.computed, report.total) == (2, 4, 2, 6)


def test_an_extended_grid_keeps_the_stored_results(extended):
    db, before, _ = extended
    after = finished_at(db)
    assert len(after) == 6 and all(after[key] == at for key, at in before.items())


def test_the_extended_study_resumes_as_the_wider_spec(extended):
    db, _, _ = extended
    assert study.study_status(db)["total"] == 6 and study.study_status(db)["remaining"] == 0


def copy_of(extended, tmp_path) -> Path:
    db, _, _ = extended
    copy = tmp_path / "copy.sqlite"
    copy.write_bytes(Path(db).read_bytes())
    return copy


def test_a_spec_that_changes_a_fixed_value_is_refused_saying_what_differs(extended, tmp_path, particle_fmu):
    db = copy_of(extended, tmp_path)
    with pytest.raises(StudyMismatch, match="holds results of another spec") as refused:
        study.run_study(spec(tmp_path, particle_fmu, ks="1e2, 1e4, 1e6", order=2), db, workers=1, progress=False)
    assert "`start_values` is {'order': 2} here, {'order': 1} there" in str(refused.value)


def test_a_spec_that_drops_stored_points_is_refused_saying_so(extended, tmp_path, particle_fmu):
    db = copy_of(extended, tmp_path)
    with pytest.raises(StudyMismatch, match="it lacks 2 of the stored points"):
        study.run_study(spec(tmp_path, particle_fmu, ks="1e2, 1e4"), db, workers=1, progress=False)


def test_new_points_from_another_build_of_the_fmu_are_refused(extended, tmp_path, particle_fmu):
    rebuilt = tmp_path / "rebuilt" / particle_fmu.name  # same name, other bytes: the FMU plus one file
    rebuilt.parent.mkdir()
    shutil.copy(particle_fmu, rebuilt)
    with zipfile.ZipFile(rebuilt, "a") as archive:
        archive.writestr("documentation/rebuilt.txt", "another build")
    db = copy_of(extended, tmp_path)
    with pytest.raises(StudyMismatch, match="the FMU's SHA-256"):
        study.run_study(spec(tmp_path, rebuilt, ks="1e2, 1e4, 1e6, 1e8"), db, workers=1, progress=False)


def test_another_timeout_resumes_the_same_study(extended, tmp_path, particle_fmu):
    db = copy_of(extended, tmp_path)
    report = study.run_study(spec(tmp_path, particle_fmu, ks="1e2, 1e4, 1e6", timeout="timeout = 30.0"), db,
                             workers=1, progress=False, timeout=45.0)
    assert (report.computed, report.already_done) == (0, 6)


def test_a_database_made_before_identities_were_stored_is_extended_from_its_specs_text(tmp_path, particle_fmu):
    db = tmp_path / "older.sqlite"
    study.run_study(spec(tmp_path, particle_fmu), db, workers=1, progress=False)
    with sqlite3.connect(str(db)) as connection:
        connection.execute("DELETE FROM meta WHERE key = 'spec_identity'")
    report = study.run_study(spec(tmp_path, particle_fmu, ks="1e2, 1e4, 1e6", name="wider.toml"), db, workers=1,
                             progress=False)
    assert (report.added, report.computed) == (2, 2)

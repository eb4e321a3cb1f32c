"""The study's results in SQLite: one row per parameter point, written in one transaction as each run ends.

Tables: ``meta`` (the spec's hash and text, the point keys, the FMU's hash)
and ``results`` (``point_key`` primary key: a point is stored at most once).
A database belongs to one study: opening it for a spec that changes what the
stored results depend on (the FMU, stop time, step, fixed values, inputs,
summaries, the swept names) is refused; a spec that only adds points (values
of swept parameters) extends it, keeping every stored result.

Schema evolution: columns added since the first release (``ADDED_COLUMNS``)
may be missing from an older database, which still opens; they are added when
a study next writes to it (reading never writes).
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS results (
    point_key TEXT PRIMARY KEY,
    params TEXT NOT NULL,
    status TEXT NOT NULL,
    message TEXT NOT NULL,
    run_time REAL,
    stopped_at REAL,
    summaries TEXT NOT NULL,
    finished_at REAL NOT NULL,
    warnings TEXT NOT NULL DEFAULT ''
);
"""


#: The tables a study database has, and only these, with their columns.
STUDY_COLUMNS = {"meta": {"key", "value"},
                 "results": {"point_key", "params", "status", "message", "run_time", "stopped_at", "summaries",
                             "finished_at", "warnings"}}
#: Columns added since the first release, with their declaration for ALTER TABLE: an older database lacks them.
ADDED_COLUMNS = {"results": {"warnings": "TEXT NOT NULL DEFAULT ''"}}
STUDY_TABLES = set(STUDY_COLUMNS)
#: How long opening waits for another process's lock on the database, s (then says it is locked).
OPEN_LOCK_WAIT = 1.5
#: How long a write waits for another process (an export reading the file) once the study runs, s.
WRITE_LOCK_WAIT = 30.0


class StudyMismatch(ValueError):
    """The database was made by a different spec."""


class NotAStudyDatabase(ValueError):
    """The file is not a stiffspring study database (corrupt, or another program's); it is left untouched."""


class DatabaseLocked(ValueError):
    """Another process holds the database's lock (a study writing to it, an open transaction)."""


class ResultStore:
    """A study database; ``create``: make the schema in a new or empty file (never in any other)."""

    def __init__(self, path, *, create: bool = True):
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise FileNotFoundError(f"no study database at {self.path}")
        if not create and self.path.stat().st_size == 0:
            raise NotAStudyDatabase(f"{self.path} is empty, not a study database")
        self.connection = sqlite3.connect(str(self.path), timeout=OPEN_LOCK_WAIT)
        try:
            tables = {name for (name,) in self.connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if not tables and create:
                with self.connection:
                    self.connection.executescript(SCHEMA)
            elif tables != STUDY_TABLES:
                raise NotAStudyDatabase(f"{self.path} is not a stiffspring study database (its tables: "
                                        f"{', '.join(sorted(tables)) or 'none'}); it was not changed")
            else:
                self._check_columns()
            self.connection.execute(f"PRAGMA busy_timeout = {int(WRITE_LOCK_WAIT * 1000)}")
        except sqlite3.OperationalError as error:
            self.connection.close()
            if "locked" in str(error):
                raise DatabaseLocked(f"{self.path} is locked by another process (a study or an export using it?); "
                                     f"it was not changed: try again when that process is done") from None
            raise NotAStudyDatabase(f"{self.path} is not a readable SQLite database ({error}); it was not changed") from None
        except sqlite3.DatabaseError as error:
            self.connection.close()
            raise NotAStudyDatabase(f"{self.path} is not a readable SQLite database ({error}); it was not changed") from None
        except NotAStudyDatabase:
            self.connection.close()
            raise

    def _check_columns(self) -> None:
        """NotAStudyDatabase when a table has other columns than a study's (another program's ``meta``)."""
        for table, expected in STUDY_COLUMNS.items():
            columns = self._columns(table)
            if not (expected - set(ADDED_COLUMNS.get(table, ()))) <= columns <= expected:
                raise NotAStudyDatabase(
                    f"{self.path} is not a stiffspring study database: its table {table!r} has the columns "
                    f"{', '.join(sorted(columns))}, a study's has {', '.join(sorted(expected))}; it was not changed")

    def _columns(self, table: str) -> set[str]:
        return {row[1] for row in self.connection.execute(f"PRAGMA table_info({table})")}

    def _add_missing_columns(self) -> None:
        """Bring an older study database up to this schema (only before writing to it)."""
        for table, added in ADDED_COLUMNS.items():
            missing = [name for name in added if name not in self._columns(table)]
            with self.connection:
                for name in missing:
                    self.connection.execute(f"ALTER TABLE {table} ADD COLUMN {name} {added[name]}")

    def meta_json(self, meta: dict, key: str, default: str = "[]"):
        """The JSON value of ``meta[key]``; NotAStudyDatabase naming the file and the field when it is not JSON."""
        return self._json(meta.get(key, default), f"the meta field {key!r}")

    def _json(self, text, where: str):
        try:
            return json.loads(text)
        except (TypeError, ValueError) as error:
            raise NotAStudyDatabase(f"{self.path}: {where} is not valid JSON ({error}): {str(text)[:80]!r}; the "
                                    "database was changed by something else than stiffspring") from None

    def close(self):
        self.connection.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- meta ---------------------------------------------------------------
    def meta(self) -> dict:
        return dict(self.connection.execute("SELECT key, value FROM meta"))

    def bind_spec(self, spec, fmu_digest: str) -> int:
        """Claim an empty database for ``spec``, or check that it belongs to the same study; returns how many
        points ``spec`` adds to the stored ones (0 for a new database or the same points).

        A spec whose :meth:`~stiffspring.spec.StudySpec.identity` equals the stored one and whose points
        include every stored point extends the study (new points need the same FMU, by SHA-256: results of
        two builds are not mixed); anything else raises StudyMismatch saying what differs.
        """
        from .spec import point_key

        self._add_missing_columns()
        meta = self.meta()
        digest = spec.digest()
        points = [point_key(p) for p in spec.points]
        entries = {"spec_hash": digest, "spec_path": str(spec.path), "spec_text": spec.path.read_text(),
                   "points": json.dumps(points), "spec_identity": json.dumps(spec.identity(), sort_keys=True)}
        if "spec_hash" not in meta:
            entries.update({"fmu": str(spec.fmu), "fmu_sha256": fmu_digest, "created": repr(time.time()),
                            "swept": json.dumps(spec.swept), "summary_columns": json.dumps(spec.summary_columns)})
            self._write_meta(entries)
            return 0
        if meta["spec_hash"] == digest:
            if "spec_identity" not in meta:  # made before identities were stored: keep it for a later extension
                self._write_meta({"spec_identity": entries["spec_identity"]})
            return 0
        stored_points = self.meta_json(meta, "points")
        added = [key for key in points if key not in set(stored_points)]
        differences = self._differences(meta, spec, stored_points, points)
        if added and meta.get("fmu_sha256") != fmu_digest:
            differences.append(f"the FMU's SHA-256 is {fmu_digest[:12]} here, {meta.get('fmu_sha256', '?')[:12]} "
                               "there (rebuilt or another FMU): new points would mix results of two builds")
        if differences:
            raise StudyMismatch(
                f"the database {self.path} holds results of another spec ({meta.get('spec_path')}, hash "
                f"{meta['spec_hash'][:12]}); this spec ({spec.path}, hash {digest[:12]}) differs: "
                + "; ".join(differences) + ". A spec may only add points (values of swept parameters) to a stored "
                "study. Use a new --db for a changed spec.")
        entries["extended"] = json.dumps(self.meta_json(meta, "extended") + [
            {"at": time.time(), "from": meta["spec_hash"], "added_points": len(added)}])
        self._write_meta(entries)
        return len(added)

    def _differences(self, meta: dict, spec, stored_points: list, points: list) -> list[str]:
        """What ``spec`` changes of the stored study, besides adding points (empty: it may extend it)."""
        if "spec_identity" in meta:
            stored = self.meta_json(meta, "spec_identity", "{}")
        else:  # a database made before identities were stored: its spec's text, read where it was
            from .spec import SpecError, spec_from_text

            try:
                stored = spec_from_text(meta.get("spec_text", ""), meta.get("spec_path", "")).identity()
            except (SpecError, OSError):
                return ["the stored spec cannot be read again to compare (its FMU or input files moved?)"]
        current = spec.identity()
        differences = [f"`{name}` is {current.get(name)!r} here, {stored.get(name)!r} there"
                       for name in sorted(set(current) | set(stored)) if current.get(name) != stored.get(name)]
        dropped = [key for key in stored_points if key not in set(points)]
        if dropped:
            differences.append(f"it lacks {len(dropped)} of the stored points (e.g. {dropped[0]})")
        return differences

    def _write_meta(self, entries: dict) -> None:
        with self.connection:
            self.connection.executemany("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", entries.items())

    # -- results --------------------------------------------------------------
    def finished(self) -> dict[str, str]:
        """point key -> status of every stored result."""
        return dict(self.connection.execute("SELECT point_key, status FROM results"))

    def record(self, key: str, point: dict, result: dict, *, replace: bool = False) -> None:
        """Store one result in its own transaction (committed when this returns)."""
        verb = "INSERT OR REPLACE" if replace else "INSERT"
        with self.connection:
            self.connection.execute(
                f"{verb} INTO results (point_key, params, status, message, run_time, stopped_at, summaries, "
                "finished_at, warnings) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (key, json.dumps(point), result["status"], result["message"], result.get("run_time"),
                 result.get("stopped_at"), json.dumps(result.get("summaries", {})), time.time(),
                 result.get("warnings", "")))

    def rows(self) -> list[dict]:
        """Every result as a flat record: the swept parameters, the summaries, status, message, run_time."""
        meta = self.meta()
        swept = self.meta_json(meta, "swept")
        columns = self.meta_json(meta, "summary_columns")
        order = {key: i for i, key in enumerate(self.meta_json(meta, "points"))}
        records = []
        warnings = "warnings" if "warnings" in self._columns("results") else "''"  # an older database's: none
        for key, params, status, message, run_time, stopped_at, summaries, finished_at, warned in (
                self.connection.execute("SELECT point_key, params, status, message, run_time, stopped_at, summaries, "
                                        f"finished_at, {warnings} FROM results")):
            params = self._json(params, f"the column 'params' of the result {key!r}")
            summaries = self._json(summaries, f"the column 'summaries' of the result {key!r}")
            record = {name: params.get(name) for name in swept}
            record.update({column: summaries.get(column) for column in columns})
            record.update(status=status, message=message, run_time=run_time, stopped_at=stopped_at,
                          finished_at=finished_at, point_key=key, warnings=warned)
            records.append(record)
        records.sort(key=lambda r: order.get(r["point_key"], len(order)))
        return records

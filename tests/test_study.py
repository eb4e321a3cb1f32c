"""Parameter studies end to end: specs, sweeps, local workers, SQLite resume, crashes, timeouts, Dask, CLI."""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import json
import math
import os
import select
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stiffspring import study
from stiffspring.runner import file_digest, run_point
from stiffspring.spec import SpecError, load_spec, sweep_points

ISSUE_LAYOUT = """
fmu = "{fmu}"
stop_time = 1.0
step = 0.01
[start_values]
order = 1
[sweep.grid]
k = [1e2, 1e4, 1e6]
method = ["implicit_euler", "explicit_euler"]
[input]
fy = 1000.0
[summary]
constraint_error = ["max", "final"]
"""


def write_spec(tmp_path, text, name="spec.toml", **fields) -> Path:
    path = tmp_path / name
    for field, value in fields.items():  # not str.format: TOML inline tables have braces
        text = text.replace("{" + field + "}", str(value))
    path.write_text(text)
    return path


@pytest.fixture
def issue_spec(tmp_path, particle_fmu):
    return write_spec(tmp_path, ISSUE_LAYOUT, fmu=particle_fmu)


def cli(*args, timeout=300, **kwargs):
    return subprocess.run([sys.executable, "-m", "stiffspring.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def read_csv(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


# -- the issue's layout, end to end ---------------------------------------------------

@pytest.fixture(scope="module")
def issue_study(tmp_path_factory, fmu_dir):
    tmp = tmp_path_factory.mktemp("study")
    spec = write_spec(tmp, ISSUE_LAYOUT, fmu=fmu_dir / "ParticleOnLine.fmu")
    db = tmp / "results.sqlite"
    report = study.run_study(spec, db, workers=2, progress=False)
    return spec, db, report


def test_the_issue_layout_runs_every_point_once(issue_study):
    spec, db, report = issue_study
    assert (report.total, report.computed, report.remaining) == (6, 6, 0)
    assert len(study.results(db)) == 6


def test_export_has_one_row_per_point_with_the_documented_columns(issue_study, tmp_path):
    _, db, _ = issue_study
    out = tmp_path / "out.csv"
    assert study.export_csv(db, out) == 6
    rows = read_csv(out)
    assert list(rows[0]) == ["k", "method", "constraint_error_max", "constraint_error_final", "status", "message",
                             "run_time"]
    assert {(float(r["k"]), r["method"]) for r in rows} == {(k, m) for k in (1e2, 1e4, 1e6)
                                                             for m in ("implicit_euler", "explicit_euler")}


def test_implicit_runs_settle_at_the_equilibrium_y_equals_fy_over_k(issue_study):
    _, db, _ = issue_study
    for record in study.results(db):
        if record["method"] == "implicit_euler":
            assert record["status"] == "ok"
            assert record["constraint_error_final"] == pytest.approx(1000.0 / record["k"], rel=1e-9)


def test_an_explicit_blow_up_is_recorded_with_the_fmus_message_and_the_study_goes_on(issue_study):
    _, db, _ = issue_study
    by_point = {(r["k"], r["method"]): r for r in study.results(db)}
    blown = by_point[(1e6, "explicit_euler")]  # h k = 1e6 * 1e-3 = 1000 > 2
    assert blown["status"] == "failed"
    assert "not physical" in blown["message"] and "h*k = 1000" in blown["message"]
    assert by_point[(1e2, "explicit_euler")]["status"] == "ok"  # h k = 0.1


def test_summaries_equal_a_run_in_this_process(issue_study):
    spec_path, db, _ = issue_study
    spec = load_spec(spec_path)
    point = {"k": 1e4, "method": "implicit_euler"}
    direct = run_point(file_digest(spec.fmu), point, spec.run_config(), fmu_path=str(spec.fmu))
    stored = next(r for r in study.results(db) if (r["k"], r["method"]) == (1e4, "implicit_euler"))
    assert direct["status"] == "ok"
    assert direct["summaries"] == {c: stored[c] for c in spec.summary_columns}


def test_status_counts_by_status(issue_study):
    _, db, _ = issue_study
    status = study.study_status(db)
    assert status["total"] == 6 and status["done"] == 6 and status["remaining"] == 0
    assert status["by_status"] == {"ok": 4, "failed": 2}  # explicit at h k = 10 and 1000


def test_running_again_computes_nothing(issue_study):
    spec, db, _ = issue_study
    before = {r["point_key"]: r["finished_at"] for r in study.results(db)}
    report = study.run_study(spec, db, workers=2, progress=False)
    assert (report.computed, report.already_done) == (0, 6)
    assert {r["point_key"]: r["finished_at"] for r in study.results(db)} == before


def test_retry_failed_reruns_only_the_failed_points_without_duplicates(issue_study):
    spec, db, _ = issue_study
    before = {r["point_key"]: r["finished_at"] for r in study.results(db)}
    report = study.run_study(spec, db, workers=1, progress=False, retry_failed=True)
    after = {r["point_key"]: r["finished_at"] for r in study.results(db)}
    assert report.computed == 2 and len(after) == 6
    assert sum(before[k] != after[k] for k in before) == 2


def test_a_database_of_another_spec_is_refused(issue_study, tmp_path, particle_fmu):
    _, db, _ = issue_study
    other = write_spec(tmp_path, ISSUE_LAYOUT.replace("k = [1e2, 1e4, 1e6]", "k = [1e3]"), fmu=particle_fmu)
    completed = cli("study", "run", other, "--db", db, "--no-progress")
    assert completed.returncode == 2
    assert "holds results of another spec" in completed.stderr and "--db" in completed.stderr


def test_plot_writes_a_heat_map(issue_study, tmp_path):
    _, db, _ = issue_study
    out = study.plot_heatmap(db, x="method", y="k", value="constraint_error_max", out=tmp_path / "map.png")
    assert out.stat().st_size > 10_000


def test_results_frame_is_a_dataframe_when_pandas_is_there(issue_study):
    _, db, _ = issue_study
    if importlib.util.find_spec("pandas") is None:
        with pytest.raises(ImportError, match="pip install pandas"):
            study.results_frame(db)
        return
    frame = study.results_frame(db)
    assert len(frame) == 6 and "constraint_error_max" in frame.columns


# -- sweeps ----------------------------------------------------------------------------

def test_grid_is_the_full_product_in_spec_order():
    points = sweep_points({"grid": {"k": [1, 2, 3], "method": ["a", "b"]}})
    assert points == [{"k": k, "method": m} for k in (1, 2, 3) for m in ("a", "b")]


def test_list_zips_and_combines_with_the_grid():
    points = sweep_points({"grid": {"k": [1, 2]}, "list": {"h": [0.1, 0.2, 0.3], "c": [0, 1, 2]}})
    assert len(points) == 6 and points[1] == {"k": 1, "h": 0.2, "c": 1}


def test_random_samples_are_reproducible_and_inside_their_ranges():
    sweep = {"random": {"samples": 50, "seed": 3, "k": {"min": 1.0, "max": 1e6, "log": True}, "method": ["a", "b"]}}
    first, second = sweep_points(sweep), sweep_points(sweep)
    assert first == second and len(first) == 50
    assert all(1.0 <= p["k"] <= 1e6 for p in first) and {p["method"] for p in first} == {"a", "b"}
    assert first != sweep_points({"random": {**sweep["random"], "seed": 4}})


def test_latin_hypercube_puts_one_sample_in_every_stratum_of_every_parameter():
    n = 40
    points = sweep_points({"latin_hypercube": {"samples": n, "seed": 7, "a": {"min": 0.0, "max": 1.0},
                                               "b": {"min": 10.0, "max": 20.0}}})
    assert sorted(int(p["a"] * n) for p in points) == list(range(n))
    assert sorted(int((p["b"] - 10.0) / 10.0 * n) for p in points) == list(range(n))


# -- bad specs ----------------------------------------------------------------------------

BAD_SPECS = [
    ("colour = 1\n", "unknown field(s) ['colour']"),
    ("[sweep.grid]\nspeed = [1]\n", "'speed' is not a variable"),
    ("[sweep.grid]\nx = [1]\n", "'x' is a output"),
    ("[sweep.list]\nk = [1, 2]\nh = [1]\n", "equal lengths"),
    ("[sweep.grid]\nk = []\n", "`sweep.grid.k` must be a non-empty list"),
    ("[sweep.random]\nsamples = 0\nk = {min = 1, max = 2}\n", "`sweep.random.samples`"),
    ("[sweep.grid]\norder = [1, 2]\n", "both swept and fixed"),
]


@pytest.mark.parametrize("extra, expected", BAD_SPECS, ids=[e for _, e in BAD_SPECS])
def test_a_bad_spec_is_refused_naming_the_field(tmp_path, particle_fmu, extra, expected):
    text = ISSUE_LAYOUT
    if extra.startswith("[sweep"):
        text = text.replace('[sweep.grid]\nk = [1e2, 1e4, 1e6]\nmethod = ["implicit_euler", "explicit_euler"]\n', "")
        text = text.replace("[input]", extra + "[input]")
    else:
        text = extra + text
    with pytest.raises(SpecError) as caught:
        load_spec(write_spec(tmp_path, text, fmu=particle_fmu))
    assert expected in str(caught.value)


@pytest.mark.parametrize("replace, expected", [
    (('stop_time = 1.0', 'stop_time = -1.0'), "`stop_time` must be > 0"),
    (('step = 0.01', 'step = 2.0'), "`step` = 2.0 is longer"),
    (('constraint_error = ["max", "final"]', 'constraint_error = ["median"]'), "`summary.constraint_error`"),
    (('fy = 1000.0', 'fy = {step_time = 0.5}'), "`input.fy`"),
])
def test_bad_values_are_refused_naming_the_field(tmp_path, particle_fmu, replace, expected):
    with pytest.raises(SpecError, match=expected.replace("[", r"\[").replace("(", r"\(")):
        load_spec(write_spec(tmp_path, ISSUE_LAYOUT.replace(*replace), fmu=particle_fmu))


def test_a_missing_fmu_names_the_path_relative_to_the_spec(tmp_path):
    with pytest.raises(SpecError, match="relative to the spec file"):
        load_spec(write_spec(tmp_path, ISSUE_LAYOUT, fmu="../nowhere/Model.fmu"))


# -- inputs ---------------------------------------------------------------------------------

def test_step_and_table_inputs_reach_the_fmu(tmp_path, particle_fmu):
    table = tmp_path / "force.csv"
    table.write_text("time,fx\n0,0\n1,10\n")
    text = ISSUE_LAYOUT.replace('fy = 1000.0', 'fy = {step_time = 0.5, before = 0.0, after = 100.0}\n'
                                               'fx = {csv = "force.csv", column = "fx"}')
    text = text.replace('constraint_error = ["max", "final"]', 'y = ["final", "min"]\nx = ["final"]')
    spec = load_spec(write_spec(tmp_path, text, fmu=particle_fmu))
    result = run_point(file_digest(spec.fmu), {"k": 1e2, "method": "implicit_euler"}, spec.run_config(),
                       fmu_path=str(spec.fmu))
    assert result["status"] == "ok"
    assert result["summaries"]["y_min"] == 0.0           # fy = 0 before t = 0.5
    assert result["summaries"]["y_final"] == pytest.approx(1.0, rel=1e-6)  # 100 / k after
    # x' = fx(t) held over each step of 0.01 at its value at the step's start: sum of 10 t_i * 0.01
    expected_x = sum(10.0 * (i * 0.01) * 0.01 for i in range(100))
    assert result["summaries"]["x_final"] == pytest.approx(expected_x, rel=1e-9)


def test_a_stop_time_a_round_off_past_a_whole_number_of_steps_takes_that_number(tmp_path, particle_fmu):
    # 0.1 + 1e-9 s in steps of 0.01 s: ten steps (the library's substep_count), the last ending at the
    # stop time, not an eleventh of 1e-9 s. That sliver would start at t = 0.1 and hold fx = 1e9 over
    # it, moving x by 1 m; on the ten steps fx is 0 throughout.
    text = ISSUE_LAYOUT.replace("stop_time = 1.0", "stop_time = 0.100000001").replace(
        "fy = 1000.0", "fx = {step_time = 0.1, before = 0.0, after = 1e9}").replace(
        'constraint_error = ["max", "final"]', 'x = ["final"]')
    spec = load_spec(write_spec(tmp_path, text, fmu=particle_fmu))
    result = run_point(file_digest(spec.fmu), {"k": 1e2, "method": "implicit_euler"}, spec.run_config(),
                       fmu_path=str(spec.fmu))
    assert result["status"] == "ok" and result["stopped_at"] == 0.100000001
    assert result["summaries"]["x_final"] == 0.0


def test_a_refused_parameter_is_a_failed_run_with_the_fmus_message(tmp_path, particle_fmu):
    spec = load_spec(write_spec(tmp_path, ISSUE_LAYOUT, fmu=particle_fmu))
    result = run_point(file_digest(spec.fmu), {"k": -1.0, "method": "implicit_euler"}, spec.run_config(),
                       fmu_path=str(spec.fmu))
    assert result["status"] == "failed" and "`k`" in result["message"] and "-1.0" in result["message"]


# -- interruptions, crashes, timeouts ----------------------------------------------------------

SLOW_LAYOUT = """
fmu = "{fmu}"
stop_time = {stop_time}
step = 0.001
timeout = {timeout}
[sweep.grid]
k = [{ks}]
[input]
fy = 1.0
[summary]
y = ["final"]
"""


def slow_spec(tmp_path, fmu, *, points=12, stop_time=2.0, timeout=600.0):
    ks = ", ".join(f"{1000.0 + i:.1f}" for i in range(points))
    return write_spec(tmp_path, SLOW_LAYOUT, fmu=fmu, stop_time=stop_time, timeout=timeout, ks=ks)


def stored_count(db) -> int:
    if not Path(db).exists():
        return 0
    try:
        with sqlite3.connect(str(db)) as connection:
            return connection.execute("SELECT COUNT(*) FROM results").fetchone()[0]
    except sqlite3.OperationalError:
        return 0


PROBE = Path(__file__).resolve().parent / "study_probe.py"
#: The longest a test waits for an event of a study: a last-resort guard against hanging forever when
#: the event never comes (a broken change), far beyond what any of them takes on a loaded machine.
#: What the tests assert is decided by the events, never by this deadline.
GUARD_SECONDS = 300.0


def default_interrupt():
    """In the child before exec: SIGINT's default action, whatever the test run inherited (a shell's
    background job ignores SIGINT, and Python then installs no KeyboardInterrupt handler)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class ProbedStudy:
    """The ``stiffspring`` command run through tests/study_probe.py, whose processes report their events
    (``stored``, ``running``, ``holding``) on stdout; ``environment`` asks it to hold (see there)."""

    def __init__(self, *args, **environment):
        self.process = subprocess.Popen([sys.executable, str(PROBE), *map(str, args)], stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, preexec_fn=default_interrupt,
                                        env={**os.environ, **environment})
        self.events: list[list[str]] = []
        self._unread = b""

    def wait_for(self, done) -> list[list[str]]:
        """Read the events as they are written until ``done(events)`` holds (an event: its line's words)."""
        pipe, deadline = self.process.stdout.fileno(), time.monotonic() + GUARD_SECONDS
        while not done(self.events):
            ready, _, _ = select.select([pipe], [], [], max(0.0, deadline - time.monotonic()))
            assert ready, f"no such event within the guard of {GUARD_SECONDS:g} s; events: {self.events}"
            chunk = os.read(pipe, 1 << 16)
            assert chunk, f"the study ended first: {self.process.stderr.read()[-2000:]}; events: {self.events}"
            *lines, self._unread = (self._unread + chunk).split(b"\n")
            self.events += [line.decode().split() for line in lines]
        return self.events

    def held(self) -> int:
        """The process that holds (stops itself), once it says so."""
        events = self.wait_for(lambda events: any(event[0] == "holding" for event in events))
        return next(int(event[1]) for event in events if event[0] == "holding")

    def running_workers(self, count: int) -> list[int]:
        """The first ``count`` workers that have taken a point, once that many have."""
        def taken(events):
            return list(dict.fromkeys(int(event[1]) for event in events if event[0] == "running"))
        return taken(self.wait_for(lambda events: len(taken(events)) >= count))[:count]


@pytest.fixture
def probed():
    """Starts :class:`ProbedStudy` runs; one still running at the end (a failed test) is killed, and with it its
    workers (which the kernel kills when their coordinator dies)."""
    runs = []

    def start(*args, **environment) -> ProbedStudy:
        runs.append(ProbedStudy(*args, **environment))
        return runs[-1]

    yield start
    for run in runs:
        if run.process.poll() is None:
            run.process.kill()
            run.process.wait()
        run.process.stdout.close()
        run.process.stderr.close()


def stopped(process) -> bool:
    """Wait until the child ``process`` stops (True) or ends (False), leaving it to be reaped by Popen.
    (No guard: it is called once the process has said it holds, and it then does one or the other.)"""
    return os.waitid(os.P_PID, process.pid, os.WSTOPPED | os.WEXITED | os.WNOWAIT).si_code == os.CLD_STOPPED


def ended(pidfds) -> bool:
    """Wait until every process of ``pidfds`` (readable once it has ended, whoever reaps it) has ended, at
    most the guard's time; whether they all did."""
    waiting, deadline = set(pidfds), time.monotonic() + GUARD_SECONDS
    while waiting and time.monotonic() < deadline:
        ready, _, _ = select.select(list(waiting), [], [], max(0.0, deadline - time.monotonic()))
        waiting -= set(ready)
    return not waiting


@pytest.mark.parametrize("how", ["SIGINT", "SIGKILL"])
def test_an_interrupted_study_resumes_computing_only_what_is_missing(tmp_path, particle_fmu, probed, how):
    spec = slow_spec(tmp_path, particle_fmu)
    db = tmp_path / "resume.sqlite"
    # The one worker stops itself as it takes the 4th point: three results are stored and no other
    # can come, so the interrupt lands on a study that cannot finish first.
    run = probed("study", "run", spec, "--db", db, "--workers", "1", "--no-progress",
                 STIFFSPRING_PROBE_HOLD_POINT=f"4 {tmp_path / 'held'}")
    run.held()
    run.process.send_signal(getattr(signal, how))
    _, stderr = run.process.communicate(timeout=GUARD_SECONDS)  # the held worker is killed with the coordinator
    if how == "SIGINT":
        assert run.process.returncode == 130 and "resume" in stderr
    first = {r["point_key"]: r["finished_at"] for r in study.results(db)}
    assert 3 <= len(first) < 12
    report = study.run_study(spec, db, workers=2, progress=False)
    final = {r["point_key"]: r["finished_at"] for r in study.results(db)}
    assert report.computed == 12 - len(first) and len(final) == 12
    assert all(final[k] == t for k, t in first.items())  # finished points were not recomputed
    assert all(r["status"] == "ok" for r in study.results(db))


def test_a_killed_coordinators_workers_stop_with_it(tmp_path, particle_fmu, probed):
    """Killed with SIGKILL, the coordinator cannot stop its workers; the kernel must (measured without:
    the workers ran on for 30 s, to the end of their points)."""
    # points of hours: a worker that outlives its coordinator does not end by itself while the test waits
    spec = slow_spec(tmp_path, particle_fmu, stop_time=1e6, timeout=1e6)
    run = probed("study", "run", spec, "--db", tmp_path / "orphans.sqlite", "--workers", "2", "--no-progress")
    # both inside a point, not waiting for one: a waiting worker ends by itself once its coordinator's pipe closes
    exits = [os.pidfd_open(pid) for pid in run.running_workers(2)]
    try:
        run.process.kill()
        run.process.wait(timeout=GUARD_SECONDS)  # not communicate(): orphaned workers would hold its pipes open
        assert ended(exits), "a worker outlived its coordinator"
    finally:
        for pidfd in exits:
            with contextlib.suppress(ProcessLookupError):
                signal.pidfd_send_signal(pidfd, signal.SIGKILL)
            os.close(pidfd)


def test_a_killed_worker_is_recorded_as_crashed_and_the_study_goes_on(tmp_path, particle_fmu, probed):
    spec = slow_spec(tmp_path, particle_fmu, points=6)
    db = tmp_path / "crash.sqlite"
    # The worker stops itself as it takes its second point (one result stored): it is killed inside a
    # run, not between two; its replacement does not stop.
    run = probed("study", "run", spec, "--db", db, "--workers", "1", "--no-progress",
                 STIFFSPRING_PROBE_HOLD_POINT=f"2 {tmp_path / 'held'}")
    os.kill(run.held(), signal.SIGKILL)
    run.process.communicate(timeout=GUARD_SECONDS)
    assert run.process.returncode == 0
    records = study.results(db)
    assert len(records) == 6
    crashed = [r for r in records if r["status"] == "crashed"]
    assert len(crashed) == 1 and "SIGKILL" in crashed[0]["message"]
    assert sum(r["status"] == "ok" for r in records) == 5


def test_a_run_over_its_timeout_is_stopped_and_recorded(tmp_path, particle_fmu):
    spec = slow_spec(tmp_path, particle_fmu, points=2, stop_time=1000.0, timeout=0.5)
    db = tmp_path / "timeout.sqlite"
    report = study.run_study(spec, db, workers=2, progress=False)
    assert report.computed == 2
    for record in study.results(db):
        assert record["status"] == "timeout" and "timeout 0.5 s" in record["message"]
        assert 0 < record["stopped_at"] < 1000.0


# -- the command line --------------------------------------------------------------------------

def test_cli_run_shows_progress_and_export_writes_the_csv(tmp_path, particle_fmu):
    spec = write_spec(tmp_path, ISSUE_LAYOUT, fmu=particle_fmu)
    db, out = tmp_path / "cli.sqlite", tmp_path / "cli.csv"
    completed = cli("study", "run", spec, "--db", db, "--workers", "2")
    assert completed.returncode == 0, completed.stderr
    assert "done 6, failed 2, running 0, remaining 0" in completed.stderr
    assert "6 runs now (2 failed)" in completed.stdout
    status = json.loads(cli("study", "status", "--db", db).stdout)
    assert status["done"] == 6
    assert cli("study", "export", "--db", db, "--csv", out).returncode == 0
    assert len(read_csv(out)) == 6
    plot = cli("study", "plot", "--db", db, "--x", "method", "--y", "k", "--value", "constraint_error_max",
               "--out", tmp_path / "cli.png")
    assert plot.returncode == 0 and (tmp_path / "cli.png").stat().st_size > 10_000


@pytest.mark.parametrize("command", [(), ("study",)])
def test_the_help_shows_an_example_of_every_study_action(command):
    completed = cli(*command, "--help")
    assert completed.returncode == 0
    for action in ("run", "status", "export", "plot"):
        assert f"stiffspring study {action} " in completed.stdout, action


def test_the_helps_example_spec_exists():
    from stiffspring.cli import STUDY_EXAMPLES

    spec = next(word for word in STUDY_EXAMPLES.split() if word.endswith(".toml"))
    assert (Path(__file__).resolve().parents[1] / spec).is_file()


def test_cli_errors_are_one_clear_line(tmp_path):
    completed = cli("study", "status", "--db", tmp_path / "none.sqlite")
    assert completed.returncode == 2 and "no study database" in completed.stderr
    assert "Traceback" not in completed.stderr


TYPED_LAYOUT = """
fmu = "{fmu}"
stop_time = 0.1
step = 0.01
{table}
[summary]
y = ["final"]
"""
A_SWEEP = "[sweep.grid]\nk = [100.0]"

WRONG_TYPES = {  # a value the FMU variable's type cannot take -> what the refusal names
    "h = 'small'": ("[start_values]\nh = \"small\"\n" + A_SWEEP, ["`start_values.h`", "'small'", "Real"]),
    "order = 1.5": ("[start_values]\norder = 1.5\n" + A_SWEEP, ["`start_values.order`", "1.5", "Integer"]),
    "method = 3": ("[start_values]\nmethod = 3\n" + A_SWEEP, ["`start_values.method`", "3", "String"]),
    "swept k = true": ("[sweep.grid]\nk = [1.0, true]", ["`sweep: k`", "True", "Real"]),
    "swept method = 1": ("[sweep.list]\nmethod = [1, 2]", ["`sweep: method`", "1", "String"]),
}


@pytest.mark.parametrize("case", WRONG_TYPES)
def test_a_value_of_the_wrong_type_is_refused_before_anything_runs(tmp_path, particle_fmu, case):
    table, expected = WRONG_TYPES[case]
    spec = write_spec(tmp_path, TYPED_LAYOUT, fmu=particle_fmu, table=table)
    db = tmp_path / "typed.sqlite"
    completed = cli("study", "run", spec, "--db", db, "--no-progress")
    assert completed.returncode == 2 and "Traceback" not in completed.stderr
    assert all(text in completed.stderr for text in expected), completed.stderr
    assert stored_count(db) == 0


def test_an_integral_float_is_an_integer(tmp_path, particle_fmu):
    spec = write_spec(tmp_path, TYPED_LAYOUT, fmu=particle_fmu, table="[start_values]\norder = 2.0\n" + A_SWEEP)
    db = tmp_path / "integral.sqlite"
    assert study.run_study(spec, db, workers=1, progress=False).computed == 1
    assert [r["status"] for r in study.results(db)] == ["ok"], study.results(db)


NOT_STUDY_DATABASES = {
    "truncated": lambda path: path.write_bytes(b"SQLite format 3\x00" + b"\x00" * 40),
    "random bytes": lambda path: path.write_bytes(bytes(range(256)) * 16),
    "another program's": lambda path: sqlite3.connect(str(path)).executescript("CREATE TABLE songs (title TEXT);"),
    # (issue 26: 9 meta rows were written into these before "no such column: point_key")
    "another program's meta and results": lambda path: sqlite3.connect(str(path)).executescript(
        "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT); CREATE TABLE results (id INTEGER, score REAL);"),
}


@pytest.mark.parametrize("command", ["run", "status"])
@pytest.mark.parametrize("kind", NOT_STUDY_DATABASES)
def test_a_file_that_is_not_a_study_database_is_refused_in_one_line_and_left_unchanged(tmp_path, issue_spec, kind,
                                                                                     command):
    db = tmp_path / "other.sqlite"
    NOT_STUDY_DATABASES[kind](db)
    before = db.read_bytes()
    args = ("study", "run", issue_spec, "--db", db, "--no-progress") if command == "run" else ("study", "status",
                                                                                              "--db", db)
    completed = cli(*args)
    assert completed.returncode == 2 and "Traceback" not in completed.stderr
    assert completed.stderr.startswith("stiffspring: error: ") and str(db) in completed.stderr
    assert len(completed.stderr.strip().splitlines()) == 1
    assert db.read_bytes() == before


def damaged(issue_study, tmp_path, sql: str) -> Path:
    """A copy of the issue study's database, changed by ``sql`` as another program could."""
    _, source, _ = issue_study
    db = tmp_path / "damaged.sqlite"
    db.write_bytes(Path(source).read_bytes())
    with sqlite3.connect(str(db)) as connection:
        connection.execute(sql)
    return db


def test_a_meta_field_that_is_not_json_is_refused_naming_the_file_and_the_field(issue_study, tmp_path):
    db = damaged(issue_study, tmp_path, "UPDATE meta SET value = '{oops' WHERE key = 'points'")
    completed = cli("study", "status", "--db", db)
    assert completed.returncode == 2 and "Traceback" not in completed.stderr
    assert str(db) in completed.stderr and "the meta field 'points' is not valid JSON" in completed.stderr


def test_a_result_row_that_is_not_json_is_refused_on_export_naming_the_row(issue_study, tmp_path):
    db = damaged(issue_study, tmp_path, "UPDATE results SET summaries = '' WHERE rowid = 1")
    completed = cli("study", "export", "--db", db, "--csv", tmp_path / "out.csv")
    assert completed.returncode == 2 and "Traceback" not in completed.stderr
    assert str(db) in completed.stderr and "the column 'summaries' of the result" in completed.stderr


def test_a_database_locked_by_another_process_is_said_so_at_once(issue_study, tmp_path):
    """Issue 26: a locked database was waited on for 31 s, then called 'not a readable SQLite database'."""
    from stiffspring.store import OPEN_LOCK_WAIT, DatabaseLocked, ResultStore

    _, source, _ = issue_study
    holder = sqlite3.connect(str(source), isolation_level=None)
    try:
        holder.execute("BEGIN EXCLUSIVE")
        with pytest.raises(DatabaseLocked, match="is locked by another process") as refused:
            ResultStore(source, create=False)
        assert str(source) in str(refused.value) and OPEN_LOCK_WAIT <= 2.0
    finally:
        holder.execute("ROLLBACK")
        holder.close()


def test_status_of_an_empty_file_is_refused_and_writes_nothing(tmp_path):
    db = tmp_path / "empty.sqlite"
    db.touch()
    completed = cli("study", "status", "--db", db)
    assert completed.returncode == 2 and "empty" in completed.stderr
    assert db.stat().st_size == 0


def test_a_study_runs_into_a_new_empty_file(tmp_path, issue_spec):
    db = tmp_path / "touched.sqlite"
    db.touch()
    assert study.run_study(issue_spec, db, workers=1, progress=False).computed == 6


# -- Dask ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dask_cluster():
    import distributed  # in the test extra: CI runs these

    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    try:
        yield cluster
    finally:
        cluster.close()


def test_a_study_on_a_dask_cluster_gives_the_local_results(dask_cluster, issue_study, tmp_path):
    spec, local_db, _ = issue_study
    db = tmp_path / "dask.sqlite"
    report = study.run_study(spec, db, scheduler=dask_cluster.scheduler_address, progress=False)
    assert report.computed == 6

    def comparable(records):
        return {r["point_key"]: (r["status"], r["constraint_error_max"], r["constraint_error_final"]) for r in records}

    assert comparable(study.results(db)) == comparable(study.results(local_db))


def test_dask_workers_share_their_hosts_cores_out_among_their_kernels_threads(dask_cluster):
    """Two one-thread workers on this machine: each gives its kernels half the cores, as local workers do."""
    import distributed

    from stiffspring.executors import kernel_threads, limit_dask_kernel_threads, workers_per_host

    def kernels_threads_in_a_task(per_host):
        limit_dask_kernel_threads(per_host)
        import numba

        return numba.get_num_threads()

    with distributed.Client(dask_cluster.scheduler_address) as client:
        per_host = workers_per_host(client.scheduler_info()["workers"])
        assert list(per_host.values()) == [2]
        futures = [client.submit(kernels_threads_in_a_task, per_host, pure=False, workers=[address])
                   for address in client.scheduler_info()["workers"]]
        assert client.gather(futures) == [kernel_threads(2)] * 2


def test_the_cli_runs_on_a_dask_scheduler_and_resumes_there(dask_cluster, tmp_path, particle_fmu):
    spec = slow_spec(tmp_path, particle_fmu, points=4, stop_time=0.2)
    db = tmp_path / "dask-cli.sqlite"
    completed = cli("study", "run", spec, "--db", db, "--scheduler", dask_cluster.scheduler_address, "--no-progress")
    assert completed.returncode == 0, completed.stderr
    assert stored_count(db) == 4
    again = cli("study", "run", spec, "--db", db, "--scheduler", dask_cluster.scheduler_address, "--no-progress")
    assert again.returncode == 0 and "0 runs now" in again.stdout
    assert all(math.isfinite(r["y_final"]) for r in study.results(db))


def test_an_interrupted_dask_study_resumes_computing_only_what_is_missing(dask_cluster, probed, tmp_path,
                                                                       particle_fmu):
    spec = slow_spec(tmp_path, particle_fmu, points=10)
    db = tmp_path / "dask-resume.sqlite"
    # The coordinator stops itself right after storing its second result; the interrupt sent meanwhile
    # lands there, before the cluster's results can be stored.
    run = probed("study", "run", spec, "--db", db, "--scheduler", dask_cluster.scheduler_address, "--no-progress",
                 STIFFSPRING_PROBE_HOLD_STORED="2")
    run.held()
    run.process.send_signal(signal.SIGINT)
    if stopped(run.process):
        os.kill(run.process.pid, signal.SIGCONT)
    _, stderr = run.process.communicate(timeout=GUARD_SECONDS)
    assert run.process.returncode == 130, stderr
    first = {r["point_key"]: r["finished_at"] for r in study.results(db)}
    assert 2 <= len(first) < 10
    report = study.run_study(spec, db, scheduler=dask_cluster.scheduler_address, progress=False)
    final = {r["point_key"]: r["finished_at"] for r in study.results(db)}
    assert report.computed == 10 - len(first) and len(final) == 10
    assert all(final[k] == t for k, t in first.items())


def test_a_script_without_the_main_guard_gets_a_clear_error_and_nothing_stored(tmp_path, particle_fmu):
    spec = write_spec(tmp_path, ISSUE_LAYOUT, fmu=particle_fmu)
    db = tmp_path / "unguarded.sqlite"
    script = tmp_path / "unguarded.py"
    script.write_text(f"from stiffspring import study\nstudy.run_study({str(spec)!r}, {str(db)!r}, workers=2, progress=False)\n")
    completed = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert completed.returncode != 0
    assert "WorkerStartupError" in completed.stderr and "__main__" in completed.stderr
    assert stored_count(db) == 0


# -- progress within a run ---------------------------------------------------------------------

def test_a_running_run_reports_how_far_it_got(tmp_path, particle_fmu):
    from stiffspring.executors import run_local
    from stiffspring.runner import file_digest
    from stiffspring.spec import load_spec, point_key

    spec = load_spec(slow_spec(tmp_path, particle_fmu, points=1, stop_time=20.0))
    config = {**spec.run_config(), "progress_interval": 0.0}
    heard, results = [], []
    run_local([(point_key(spec.points[0]), spec.points[0])], file_digest(spec.fmu), str(spec.fmu), config,
              lambda key, point, result: results.append(result), workers=1,
              on_progress=lambda key, fraction: heard.append(fraction))
    assert results and results[0]["status"] == "ok"
    assert len(heard) > 10 and heard == sorted(heard) and 0 < heard[0] and heard[-1] < 1


def test_the_bar_counts_a_running_runs_fraction_and_then_the_whole_run():
    bar = study._Progress(total=3, done=0, failed=0, enabled=True)
    try:
        bar.advance("a", 0.25)
        bar.advance("a", 0.5)
        bar.advance("b", 0.1)
        assert bar.bar.n == pytest.approx(0.6)
        bar.update("ok", "a")
        assert bar.bar.n == pytest.approx(1.1) and bar.running == {"b": 0.1}
        assert "done 1, failed 0, running 1, remaining 2" in str(bar.bar)
    finally:
        bar.close()


def test_local_workers_share_the_cores_out_among_their_kernels_threads():
    from stiffspring.executors import kernel_threads

    assert [kernel_threads(workers, cores=2) for workers in (1, 2, 3)] == [2, 1, 1]
    assert kernel_threads(2, cores=8) == 4


def test_a_workers_kernel_threads_leave_a_count_the_user_chose(monkeypatch):
    from stiffspring.executors import limit_kernel_threads

    monkeypatch.setenv("NUMBA_NUM_THREADS", "3")
    limit_kernel_threads(1)
    assert os.environ["NUMBA_NUM_THREADS"] == "3"
    monkeypatch.delenv("NUMBA_NUM_THREADS")
    limit_kernel_threads(1)
    assert os.environ["NUMBA_NUM_THREADS"] == "1"

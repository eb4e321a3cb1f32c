"""The study's heat map (issue 25, point 5): values in the cells, the question's threshold marked, a legend
naming every status shown, a colour scale that one outlier does not set; and Dask workers of one thread."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from collections import Counter

import pytest

from stiffspring import study
from stiffspring.executors import WorkerThreadsError
from stiffspring.store import ResultStore

LAYOUT = """
fmu = "{fmu}"
stop_time = 0.2
step = 0.01
[start_values]
order = 1
[sweep.grid]
k = [1e2, 1e3, 1e4, 1e5, 1e6, 1e7]
method = ["implicit_euler", "explicit_euler"]
[input]
fy = 1000.0
[summary]
constraint_error = ["max"]
"""
#: The blown-up value one "ok" cell is given (issue 25: strain 1e8 among values of 1e-3 to 10).
OUTLIER = 1e8
THRESHOLD = 1e-1


@pytest.fixture(scope="module")
def plotted(tmp_path_factory, fmu_dir):
    """A real study (explicit Euler fails from k = 1e4 at h = 1e-3), then, as the executors record them, one
    point as a timeout and one ok point blown up to ``OUTLIER``; the heat map's figure of it."""
    import matplotlib

    matplotlib.use("Agg")
    tmp = tmp_path_factory.mktemp("plot")
    spec = tmp / "spec.toml"
    spec.write_text(LAYOUT.replace("{fmu}", str(fmu_dir / "ParticleOnLine.fmu")))
    db = tmp / "plot.sqlite"
    study.run_study(spec, db, workers=2, progress=False)
    with ResultStore(db) as store:
        by_point = {(r["k"], r["method"]): r for r in store.rows()}
        for (k, method), result in {(1e7, "implicit_euler"): {"status": "timeout", "message": "killed"},
                                    (1e3, "explicit_euler"): {"status": "ok", "message": "",
                                                              "summaries": {"constraint_error_max": OUTLIER}}}.items():
            store.record(by_point[(k, method)]["point_key"], {"k": k, "method": method}, result, replace=True)
    records = study.results(db)
    figure = study.heatmap_figure(records, x="method", y="k", value="constraint_error_max", threshold=THRESHOLD)
    return db, records, figure


def ok_values(records):
    return [r["constraint_error_max"] for r in records if r["status"] == "ok"]


def test_every_ok_cell_shows_its_value(plotted):
    _, records, figure = plotted
    marks = {"x", "T", "C", "E", "?"}
    written = Counter(text.get_text() for text in figure.axes[0].texts if text.get_text() not in marks)
    assert written == Counter(f"{v:.2g}" for v in ok_values(records))


def test_every_status_shown_is_in_the_legend(plotted):
    _, records, figure = plotted
    labels = [text.get_text() for text in figure.legends[0].get_texts()]
    assert {r["status"] for r in records} == {"ok", "failed", "timeout"}
    assert any(label.startswith("T: timeout") for label in labels)
    assert any(label.startswith("x: failed") for label in labels)
    assert any(label.startswith("ok") for label in labels)


def test_cells_at_or_below_the_threshold_are_outlined(plotted):
    from matplotlib.patches import Rectangle

    _, records, figure = plotted
    outlined = [patch for patch in figure.axes[0].patches if isinstance(patch, Rectangle) and not patch.fill]
    assert len(outlined) == sum(v <= THRESHOLD for v in ok_values(records)) == 3  # 0.1, 0.01, 0.001


def test_one_outlier_does_not_set_the_colour_scale(plotted):
    _, records, figure = plotted
    norm = figure.axes[0].images[0].norm
    assert norm.vmax == max(v for v in ok_values(records) if v != OUTLIER) == pytest.approx(10.0)  # fy / k at 1e2


def test_the_outlier_is_named_in_the_legend(plotted):
    _, _, figure = plotted
    assert any(text.get_text().startswith("above the colour scale") for text in figure.legends[0].get_texts())


@pytest.mark.parametrize("values, log, expected", [
    ([1e-3, 1e-2, 1e-1, 1.0, 10.0], True, (1e-3, 10.0)),          # no outlier: the range
    ([1e-3, 1e-2, 1e-1, 1.0, 10.0, 1e8], True, (1e-3, 10.0)),     # one far above
    ([1.0, 2.0, 3.0, 4.0, 5.0, 1000.0], False, (1.0, 5.0)),       # linear
])
def test_colour_limits_leave_out_one_outlier(values, log, expected):
    low, high = study.colour_limits(values, log=log)
    assert (low, high) == pytest.approx(expected)


def test_the_cli_plot_takes_a_threshold(plotted, tmp_path):
    db, _, _ = plotted
    out = tmp_path / "threshold.png"
    completed = subprocess.run([sys.executable, "-m", "stiffspring.cli", "study", "plot", "--db", str(db), "--x",
                                "method", "--y", "k", "--value", "constraint_error_max", "--threshold", "1e-3",
                                "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0 and out.stat().st_size > 10_000, completed.stderr


# -- Dask: one thread per worker ------------------------------------------------------------------------------

def test_a_dask_worker_of_two_threads_is_refused_naming_the_setting(tmp_path, particle_fmu):
    import distributed

    spec = tmp_path / "spec.toml"
    spec.write_text(LAYOUT.replace("{fmu}", str(particle_fmu)))
    db = tmp_path / "threads.sqlite"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None) as cluster:
        with pytest.raises(WorkerThreadsError) as refused:
            study.run_study(spec, db, scheduler=cluster.scheduler_address, progress=False)
    message = str(refused.value)
    assert "nthreads = 2" in message and "threads_per_worker" in message and "--nthreads 1" in message
    with sqlite3.connect(str(db)) as connection:
        assert connection.execute("SELECT COUNT(*) FROM results").fetchone()[0] == 0

"""Parameter studies: the Python API under ``stiffspring study`` (usable from a notebook).

>>> report = run_study("studies/eps_question.toml", "eps.sqlite")   # doctest: +SKIP
>>> records = results("eps.sqlite")                                  # doctest: +SKIP
>>> frame = results_frame("eps.sqlite")    # a pandas DataFrame     # doctest: +SKIP

Each result is stored the moment its run ends; running a study again on the
same database computes only the points it lacks (``retry_failed=True`` also
re-runs those that failed, timed out or crashed).
"""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .executors import run_dask, run_local
from .runner import file_digest
from .spec import load_spec, point_key
from .store import ResultStore

FAILED_STATUSES = ("failed", "timeout", "crashed", "error")


@dataclass
class StudyReport:
    """What one ``run_study`` call did."""

    total: int            # points in the spec
    already_done: int     # stored before this call (kept, not recomputed)
    computed: int         # runs finished by this call
    failed: int           # of those, not "ok"
    seconds: float
    interrupted: bool = False

    @property
    def remaining(self) -> int:
        return self.total - self.already_done - self.computed


class _Progress:
    """A tqdm bar with done / failed / remaining counts (tqdm gives the rate and the ETA)."""

    def __init__(self, total: int, done: int, failed: int, enabled: bool):
        self.failed = failed
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="run", desc="study", file=sys.stderr,
                            dynamic_ncols=True, smoothing=0.1)
            self._postfix()

    def _postfix(self):
        remaining = self.bar.total - self.bar.n
        self.bar.set_postfix_str(f"done {self.bar.n}, failed {self.failed}, remaining {remaining}")

    def update(self, status: str):
        if status != "ok":
            self.failed += 1
        if self.bar is not None:
            self.bar.update(1)
            self._postfix()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_study(spec_path, db, *, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, retry_failed: bool = False) -> StudyReport:
    """Run the points of the spec at ``spec_path`` that ``db`` lacks; returns a :class:`StudyReport`.

    ``scheduler``: the address of a Dask distributed scheduler; without it, ``workers``
    local processes (default: one per core). Raises SpecError / StudyMismatch before
    anything runs when the spec is invalid or the database belongs to another spec.
    A KeyboardInterrupt stops the study after storing every finished result; the
    report then says ``interrupted``.
    """
    spec = load_spec(spec_path)
    started = time.perf_counter()
    digest = file_digest(spec.fmu)
    with ResultStore(db) as store:
        store.bind_spec(spec, digest)
        stored = store.finished()
        redo = {k for k, status in stored.items() if status in FAILED_STATUSES} if retry_failed else set()
        tasks = [(key, p) for p in spec.points if (key := point_key(p)) not in stored or key in redo]
        already = len(stored) - len(redo)
        failed_before = sum(1 for k, s in stored.items() if s != "ok" and k not in redo)
        bar = _Progress(len(spec.points), already, failed_before, progress)
        counts = {"computed": 0, "failed": 0}

        def on_result(key, point, result):
            store.record(key, point, result, replace=key in redo)
            counts["computed"] += 1
            counts["failed"] += result["status"] != "ok"
            bar.update(result["status"])

        interrupted = False
        try:
            if scheduler:
                run_dask(tasks, digest, str(spec.fmu), spec.run_config(), on_result, scheduler=scheduler)
            else:
                run_local(tasks, digest, str(spec.fmu), spec.run_config(), on_result, workers=workers)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    return StudyReport(len(spec.points), already, counts["computed"], counts["failed"],
                       time.perf_counter() - started, interrupted)


def study_status(db) -> dict:
    """Counts of the study in ``db``: total, done, by status, remaining."""
    with ResultStore(db, create=False) as store:
        meta = store.meta()
        stored = store.finished()
        total = len(store.meta_json(meta, "points"))
    by_status: dict[str, int] = {}
    for status in stored.values():
        by_status[status] = by_status.get(status, 0) + 1
    return {"spec": meta.get("spec_path"), "spec_hash": meta.get("spec_hash"), "fmu": meta.get("fmu"),
            "total": total, "done": len(stored), "by_status": by_status, "remaining": total - len(stored)}


def results(db) -> list[dict]:
    """Every stored result as a record: swept parameters, ``<output>_<statistic>``, status, message, run_time."""
    with ResultStore(db, create=False) as store:
        return store.rows()


def results_frame(db):
    """The results as a pandas DataFrame (needs pandas)."""
    try:
        import pandas
    except ImportError:
        raise ImportError("results_frame needs pandas (pip install pandas); results() gives plain records") from None
    return pandas.DataFrame.from_records(results(db))


def export_columns(db) -> list[str]:
    with ResultStore(db, create=False) as store:
        meta = store.meta()
        return store.meta_json(meta, "swept") + store.meta_json(meta, "summary_columns") + ["status", "message",
                                                                                              "run_time"]


def export_csv(db, out) -> int:
    """Write one row per parameter point; returns the number of rows."""
    columns = export_columns(db)
    records = results(db)
    with open(out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for record in records:
            writer.writerow({c: ("" if record.get(c) is None else record.get(c)) for c in columns})
    return len(records)


def plot_heatmap(db, *, x: str, y: str, value: str, out, facet: str | None = None, log: bool = True) -> Path:
    """A heat map of ``value`` over the swept ``x`` and ``y`` (one panel per ``facet`` value), failures marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    records = results(db)
    if not records:
        raise ValueError(f"the study database {db} has no results yet")
    for name in (x, y, value) + ((facet,) if facet else ()):
        if name not in records[0]:
            raise ValueError(f"{name!r} is not a column of the results; columns: {', '.join(records[0])}")
    facets = sorted({r[facet] for r in records}, key=str) if facet else [None]
    xs = sorted({r[x] for r in records}, key=lambda v: (isinstance(v, str), v))
    ys = sorted({r[y] for r in records}, key=lambda v: (isinstance(v, str), v))
    figure, axes = plt.subplots(1, len(facets), figsize=(4.6 * len(facets) + 1.2, 4.0), squeeze=False,
                                layout="constrained")
    finite = [r[value] for r in records if r["status"] == "ok" and isinstance(r[value], (int, float))
              and math.isfinite(r[value]) and (r[value] > 0 or not log)]
    low, high = (min(finite), max(finite)) if finite else (1e-300, 1.0)
    if log:  # at most 12 decades: a blown-up run (1e100) would flatten every other colour
        high = min(max(high, low * 10), low * 1e12)
    norm = matplotlib.colors.LogNorm(low, high, clip=True) if log and finite else None
    image = None
    for axis, level in zip(axes[0], facets):
        grid = np.full((len(ys), len(xs)), np.nan)
        failed = []
        for r in records:
            if facet and r[facet] != level:
                continue
            i, j = ys.index(r[y]), xs.index(r[x])
            if r["status"] != "ok":
                failed.append((j, i, r["status"]))
            elif isinstance(r[value], (int, float)):
                grid[i, j] = r[value]
        image = axis.imshow(grid, origin="lower", aspect="auto", cmap="viridis", norm=norm,
                            vmin=None if norm else low, vmax=None if norm else high)
        for j, i, status in failed:
            axis.text(j, i, "x" if status == "failed" else status[0].upper(), ha="center", va="center",
                      color="red", fontsize=11, fontweight="bold")
        axis.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xs], rotation=45,
                        fontsize=7)
        axis.set_yticks(range(len(ys)), [f"{v:g}" if isinstance(v, float) else str(v) for v in ys], fontsize=7)
        axis.set_xlabel(x)
        axis.set_ylabel(y)
        axis.set_title(f"{facet} = {level}" if facet else value, fontsize=9)
    figure.colorbar(image, ax=axes.ravel().tolist(), extend="max" if log else "neither",
                    label=f"{value} (x: run failed, e.g. blow-up)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out

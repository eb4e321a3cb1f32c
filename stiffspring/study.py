"""Parameter studies: the Python API under ``stiffspring study`` (usable from a notebook).

>>> report = run_study("studies/eps_question.toml", "eps.sqlite")   # doctest: +SKIP
>>> records = results("eps.sqlite")                                  # doctest: +SKIP
>>> frame = results_frame("eps.sqlite")    # a pandas DataFrame     # doctest: +SKIP

Each result is stored the moment its run ends; running a study again on the
same database computes only the points it lacks (``retry_failed=True`` also
re-runs those that failed, timed out or crashed). A spec that only adds points
to a stored study (values of swept parameters) extends it: only the new points run.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .executors import run_dask, run_local
from .runner import file_digest, try_values
from .spec import SpecError, StudySpec, load_spec, point_key
from .store import ResultStore

FAILED_STATUSES = ("failed", "timeout", "crashed", "error")
#: Distinct failure messages a report keeps (the first ones seen): enough to say why, short enough to read.
MAX_REASONS = 3
#: Points tried per value before a study runs (see check_values): a value refused at this many points
#: that share it is taken to be refused at all of them; each trial is one instantiation.
MAX_TRIALS_PER_VALUE = 8


@dataclass
class StudyReport:
    """What one ``run_study`` call did."""

    total: int            # points in the spec
    already_done: int     # stored before this call (kept, not recomputed)
    computed: int         # runs finished by this call
    failed: int           # of those, not "ok"
    seconds: float
    interrupted: bool = False
    added: int = 0        # points this spec added to a stored study (an extended grid)
    failed_by_status: dict = field(default_factory=dict)   # status -> runs of this call
    reasons: list = field(default_factory=list)            # the first distinct failure messages of this call

    @property
    def remaining(self) -> int:
        return self.total - self.already_done - self.computed

    @property
    def all_failed(self) -> bool:
        """Every run of this call failed (and there was at least one): the study answered nothing new."""
        return self.computed > 0 and self.failed == self.computed

    def failure_summary(self) -> str:
        """``2 of 6 runs failed (failed: 2); why: ...``; empty when none failed."""
        if not self.failed:
            return ""
        statuses = ", ".join(f"{status}: {count}" for status, count in sorted(self.failed_by_status.items()))
        why = "".join(f"\n  - {reason}" for reason in self.reasons)
        return f"{self.failed} of {self.computed} runs failed ({statuses}); why (first distinct messages):{why}"


class _Progress:
    """A tqdm bar with done / failed / remaining counts (tqdm gives the rate and the ETA)."""

    def __init__(self, total: int, done: int, failed: int, enabled: bool):
        self.failed = failed
        self.running: dict = {}  # key -> the fraction of a running run the bar already shows
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="run", desc="study", file=sys.stderr,
                            dynamic_ncols=True, smoothing=0.1)
            self._postfix()

    def _postfix(self):
        done = round(self.bar.n - sum(self.running.values()))
        self.bar.set_postfix_str(f"done {done}, failed {self.failed}, running {len(self.running)}, "
                                 f"remaining {self.bar.total - done}")

    def update(self, status: str, key=None):
        """A run ended (``key``: the one whose progress was shown)."""
        if status != "ok":
            self.failed += 1
        if self.bar is not None:
            self.bar.update(1 - self.running.pop(key, 0.0))
            self._postfix()

    def advance(self, key, fraction: float):
        """A running run reached ``fraction`` of its stop time: the bar moves by what it gained."""
        if self.bar is not None and 0.0 <= fraction < 1.0:
            self.bar.update(fraction - self.running.get(key, 0.0))
            self.running[key] = fraction

    def close(self):
        if self.bar is not None:
            self.bar.close()


def check_values(spec: StudySpec, digest: str) -> None:
    """Refuse, before any run, values the FMU refuses at initialization at every point (SpecError naming the
    variable and the value). A String (a scene, a method) is checked by the FMU only when it is
    initialized: a misspelt scene failed every run of a study that then reported success.

    The FMU is instantiated (and initialized, no step taken) with the fixed values and the first point's;
    and for each distinct value of a swept String parameter, with the first point that has it. A refused
    point is not yet a refused value: a combination may be refused (``symplectic_euler`` needs ``order`` =
    2, swept beside it), so the next points of the same value are tried, up to ``MAX_TRIALS_PER_VALUE``.
    Refused numbers at single points are left to the runs, stored as failed with the FMU's message.
    """
    from fmpy import read_model_description

    variables = {v.name: v for v in read_model_description(str(spec.fmu)).modelVariables}
    fixed = {**spec.start_values, **{signal.name: signal.at(0.0) for signal in spec.inputs}}
    strings = [name for name in {**fixed, **spec.points[0]} if variables[name].type == "String"]
    groups = [(None, None, list(spec.points))]  # (the String variable, its value, the points that have it)
    for name in spec.swept:
        if name in strings:
            for value in dict.fromkeys(p[name] for p in spec.points):
                groups.append((name, value, [p for p in spec.points if p[name] == value]))
    verdicts: dict[str, str | None] = {}  # point key -> refusal (None: accepted)
    for name, value, points in groups:
        refusal = None
        for point in points[:MAX_TRIALS_PER_VALUE]:
            key = point_key(point)
            if key not in verdicts:
                verdicts[key] = try_values(digest, str(spec.fmu), [{**fixed, **point}])[0]
            refusal = verdicts[key]
            if refusal is None:
                break
        if refusal is None:
            continue
        first = {**fixed, **points[0]}
        if name is None:  # every point tried refused: name the String the FMU's message quotes, if it quotes one
            name = next((n for n in strings if f"'{first[n]}'" in refusal or f'"{first[n]}"' in refusal), None)
        tried = min(len(points), MAX_TRIALS_PER_VALUE)
        if name is not None:
            where = f"start_values.{name}" if name in spec.start_values else f"sweep: {name}"
            raise SpecError(f"`{where}` = {first[name]!r}: the FMU refused it at initialization (tried at "
                            f"{tried} point(s) before running any): {refusal}")
        raise SpecError(f"the spec's values are refused by the FMU at initialization (tried at {tried} point(s) "
                        f"before running any, the first {spec.points[0]}): {refusal}")


def run_study(spec_path, db, *, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, retry_failed: bool = False, timeout: float | None = None) -> StudyReport:
    """Run the points of the spec at ``spec_path`` that ``db`` lacks; returns a :class:`StudyReport`.

    ``scheduler``: the address of a Dask distributed scheduler; without it, ``workers``
    local processes (default: one per core). Raises SpecError / StudyMismatch before
    anything runs when the spec is invalid (values the FMU refuses at initialization
    included: see :func:`check_values`) or the database belongs to another study; a
    spec that only adds points extends the stored study. ``timeout``: seconds per run,
    instead of the spec's ``timeout`` (default 600 s, ``spec.DEFAULT_TIMEOUT``).
    A KeyboardInterrupt stops the study after storing every finished result; the
    report then says ``interrupted``.
    """
    spec = load_spec(spec_path)
    if timeout is not None:
        spec = spec.with_timeout(timeout)
    started = time.perf_counter()
    digest = file_digest(spec.fmu)
    check_values(spec, digest)
    with ResultStore(db) as store:
        added = store.bind_spec(spec, digest)
        stored = store.finished()
        redo = {k for k, status in stored.items() if status in FAILED_STATUSES} if retry_failed else set()
        tasks = [(key, p) for p in spec.points if (key := point_key(p)) not in stored or key in redo]
        already = len(stored) - len(redo)
        failed_before = sum(1 for k, s in stored.items() if s != "ok" and k not in redo)
        bar = _Progress(len(spec.points), already, failed_before, progress)
        counts = {"computed": 0, "failed": 0}
        failed_by_status: dict[str, int] = {}
        reasons: list[str] = []

        def on_result(key, point, result):
            store.record(key, point, result, replace=key in redo)
            counts["computed"] += 1
            if result["status"] != "ok":
                counts["failed"] += 1
                failed_by_status[result["status"]] = failed_by_status.get(result["status"], 0) + 1
                reason = f"{result['status']}: {result['message']}"
                if len(reasons) < MAX_REASONS and reason not in reasons:
                    reasons.append(reason)
            bar.update(result["status"], key)

        interrupted = False
        try:
            if scheduler:
                run_dask(tasks, digest, str(spec.fmu), spec.run_config(), on_result, scheduler=scheduler)
            else:
                run_local(tasks, digest, str(spec.fmu), spec.run_config(), on_result, workers=workers,
                          on_progress=bar.advance)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    return StudyReport(len(spec.points), already, counts["computed"], counts["failed"],
                       time.perf_counter() - started, interrupted, added, failed_by_status, reasons)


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


#: The letter drawn in a cell per status that is not ``ok``, and its legend text.
STATUS_MARKS = {"failed": ("x", "failed (FMU refused, e.g. blow-up)"), "timeout": ("T", "timeout"),
                "crashed": ("C", "crashed (the worker died)"), "error": ("E", "error (the run raised)")}
#: Interquartile ranges beyond the quartiles at which a value leaves the colour scale (Tukey's fences):
#: one blown-up run must not flatten the colours of every other cell. (3, the far-out fences, kept 1e8
#: on a scale of values from 1e-3 to 10: their logarithms' quartiles are 2.5 decades apart.)
OUTLIER_FENCE = 1.5


def colour_limits(values, *, log: bool) -> tuple[float, float]:
    """The colour scale's (low, high) for ``values`` (finite; positive with ``log``): the range of the values
    within ``OUTLIER_FENCE`` interquartile ranges of the quartiles (of the logarithms with ``log``).

    Chosen over the min and max (one outlier, strain 1e8 among 1e-2s, flattened a panel) and over fixed
    percentiles (with a few cells a 95th percentile is half the outlier's value).
    """
    import numpy as np

    data = np.log10(np.asarray(values, dtype=float)) if log else np.asarray(values, dtype=float)
    if data.size == 0:
        return (1e-300, 1.0) if log else (0.0, 1.0)
    q1, q3 = np.percentile(data, [25, 75])
    spread = OUTLIER_FENCE * (q3 - q1)
    inside = data[(data >= q1 - spread) & (data <= q3 + spread)]
    low, high = float(inside.min()), float(inside.max())
    if high == low:  # one value (or all equal): a scale around it
        half_width = 1.0 if log or low == 0 else abs(low) * 0.1  # a decade each side on a log scale
        low, high = low - half_width, high + half_width
    return (10 ** low, 10 ** high) if log else (low, high)


def plot_heatmap(db, *, x: str, y: str, value: str, out, facet: str | None = None, log: bool = True,
                 threshold: float | None = None) -> Path:
    """A heat map of ``value`` over the swept ``x`` and ``y`` (one panel per ``facet`` value), written to ``out``.

    Each ok cell shows its value; a run that did not end ok shows its status's letter (legend below);
    cells at or below ``threshold`` are outlined; the colour scale ignores outliers (:func:`colour_limits`)
    and colours the cells beyond it with its end colours (their values are still written).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure = heatmap_figure(results(db), x=x, y=y, value=value, facet=facet, log=log, threshold=threshold,
                            source=db)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def heatmap_figure(records, *, x: str, y: str, value: str, facet: str | None = None, log: bool = True,
                   threshold: float | None = None, source=None):
    """The matplotlib figure of :func:`plot_heatmap` for ``records`` (as :func:`results` gives them)."""
    import matplotlib
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    if not records:
        raise ValueError(f"the study database {source} has no results yet")
    for name in (x, y, value) + ((facet,) if facet else ()):
        if name not in records[0]:
            raise ValueError(f"{name!r} is not a column of the results; columns: {', '.join(records[0])}")
    if threshold is not None and (not math.isfinite(threshold) or (log and threshold <= 0)):
        raise ValueError(f"--threshold must be a finite number (> 0 on a log scale), got {threshold!r}")
    facets = sorted({r[facet] for r in records}, key=str) if facet else [None]
    xs = sorted({r[x] for r in records}, key=lambda v: (isinstance(v, str), v))
    ys = sorted({r[y] for r in records}, key=lambda v: (isinstance(v, str), v))
    figure, axes = plt.subplots(1, len(facets), figsize=(4.6 * len(facets) + 1.2, 4.6), squeeze=False,
                                layout="constrained")

    def shown(r):
        return (r["status"] == "ok" and isinstance(r[value], (int, float)) and math.isfinite(r[value])
                and (r[value] > 0 or not log))

    low, high = colour_limits([r[value] for r in records if shown(r)], log=log)
    colours = matplotlib.colormaps["viridis"].with_extremes(over="magenta", under="cyan", bad="white")
    norm = matplotlib.colors.LogNorm(low, high) if log else matplotlib.colors.Normalize(low, high)
    fontsize = max(4.5, min(8.0, 64.0 / max(len(xs), len(ys))))
    statuses, beyond = set(), set()
    image = None
    for axis, level in zip(axes[0], facets):
        grid = np.full((len(ys), len(xs)), np.nan)
        for r in records:
            if facet and r[facet] != level:
                continue
            i, j = ys.index(r[y]), xs.index(r[x])
            if r["status"] != "ok":
                statuses.add(r["status"])
                mark = STATUS_MARKS.get(r["status"], ("?", r["status"]))[0]
                axis.text(j, i, mark, ha="center", va="center", color="red", fontsize=11, fontweight="bold")
                continue
            if not shown(r):
                continue
            grid[i, j] = r[value]
            beyond.update({"above"} if r[value] > high else {"below"} if r[value] < low else set())
            # dark text on the light end of viridis (and on the cyan/magenta of the ends), light on the dark
            light_cell = r[value] > high or r[value] < low or norm(r[value]) > 0.55
            axis.text(j, i, f"{r[value]:.2g}", ha="center", va="center", fontsize=fontsize,
                      color="black" if light_cell else "white")
            if threshold is not None and r[value] <= threshold:
                axis.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=2))
        image = axis.imshow(grid, origin="lower", aspect="auto", cmap=colours, norm=norm)
        axis.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xs], rotation=45,
                        fontsize=7)
        axis.set_yticks(range(len(ys)), [f"{v:g}" if isinstance(v, float) else str(v) for v in ys], fontsize=7)
        axis.set_xlabel(x)
        axis.set_ylabel(y)
        axis.set_title(f"{facet} = {level}" if facet else value, fontsize=9)
    extend = {frozenset(): "neither", frozenset({"above"}): "max", frozenset({"below"}): "min"}.get(
        frozenset(beyond), "both")
    figure.colorbar(image, ax=axes.ravel().tolist(), extend=extend, label=value)
    handles = [Patch(facecolor=colours(0.6), label="ok (its value written)")]
    handles += [Line2D([], [], linestyle="none", marker=f"${STATUS_MARKS[s][0]}$", color="red", markersize=8,
                       label=f"{STATUS_MARKS[s][0]}: {STATUS_MARKS[s][1]}") for s in STATUS_MARKS if s in statuses]
    handles += [Line2D([], [], linestyle="none", marker="$?$", color="red", label=f"?: {s}")
                for s in sorted(statuses - set(STATUS_MARKS))]
    if "above" in beyond:
        handles.append(Patch(facecolor="magenta", label=f"above the colour scale (> {high:.2g}, an outlier)"))
    if "below" in beyond:
        handles.append(Patch(facecolor="cyan", label=f"below the colour scale (< {low:.2g}, an outlier)"))
    if threshold is not None:
        handles.append(Patch(fill=False, edgecolor="red", linewidth=2, label=f"{value} <= {threshold:g}"))
    figure.legend(handles=handles, loc="outside lower center", ncol=min(len(facets) + 1, 3, len(handles)),
                  fontsize=7, frameon=False)
    return figure

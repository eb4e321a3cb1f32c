"""Study specifications (TOML): what to run, and the parameter points of the sweep.

Layout (paths relative to the spec file)::

    fmu = "../dist/ParticleOnLine.fmu"     # or a built-in name: ParticleOnLine, MassSpring, DragController
    stop_time = 1.0                        # s
    step = 0.01                            # communication step, s
    timeout = 60.0                         # optional: seconds per run before it is stopped (status "timeout")

    [start_values]                         # fixed for every run
    order = 1

    [sweep.grid]                           # full grid: every combination
    k = [1e2, 1e4, 1e6]
    method = ["implicit_euler", "explicit_euler"]

    [sweep.list]                           # optional: listed points (equal-length lists, zipped)
    h = [1e-3, 1e-4]
    c = [0.0, 0.5]

    [sweep.random]                         # optional: random samples (or [sweep.latin_hypercube])
    samples = 20
    seed = 1
    m = {min = 0.1, max = 10.0, log = true}
    x0 = [0.0, 0.5]                        # a list: a uniform choice

    [input]                                # the FMU's inputs over time
    fy = 1000.0                                         # constant
    fx = {step_time = 0.5, before = 0.0, after = 10.0}  # a step
    # fx = {csv = "force.csv", column = "fx"}           # a table with a "time" column, linearly interpolated

    [summary]                              # outputs to summarise: final, max, min, max_abs, rms
    constraint_error = ["max", "final"]

The sweeps present are combined as a product (grid x list x samples). Every
error is a :class:`SpecError` naming the field and the value.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .locations import fmu_folder

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

import numpy as np

STATISTICS = ("final", "max", "min", "max_abs", "rms")
BUILT_IN_FMUS = ("ParticleOnLine", "MassSpring", "DragController")
SWEEP_KINDS = ("grid", "list", "random", "latin_hypercube")
TOP_LEVEL_KEYS = {"fmu", "stop_time", "step", "timeout", "start_values", "sweep", "input", "summary"}
#: Seconds one run may take before it is stopped (status "timeout") when neither the spec's ``timeout`` nor
#: ``--timeout`` says otherwise: long enough for a cloth:20 run at high stiffness (measured up to 584 s).
DEFAULT_TIMEOUT = 600.0


class SpecError(ValueError):
    """A study spec that cannot be run; the message names the field."""


@dataclass(frozen=True)
class InputSignal:
    """One input of the FMU over time: ``constant``, ``step`` or ``table``."""

    name: str
    kind: str
    value: float = 0.0
    step_time: float = 0.0
    before: float = 0.0
    after: float = 0.0
    times: tuple = ()
    values: tuple = ()

    def at(self, t: float) -> float:
        """The value at the start of the communication step beginning at ``t`` (held over the step)."""
        if self.kind == "constant":
            return self.value
        if self.kind == "step":
            return self.after if t >= self.step_time else self.before
        return float(np.interp(t, self.times, self.values))


@dataclass(frozen=True)
class StudySpec:
    """A parsed, checked study spec."""

    path: Path
    fmu: Path
    stop_time: float
    step: float
    timeout: float
    start_values: dict
    sweep: dict
    inputs: tuple
    summary: dict
    points: tuple = field(repr=False, default=())

    @property
    def swept(self) -> list[str]:
        """The swept parameter names, in spec order."""
        names = []
        for kind in SWEEP_KINDS:
            names += [n for n in self.sweep.get(kind, {}) if n not in ("samples", "seed")]
        return names

    @property
    def summary_columns(self) -> list[str]:
        return [f"{output}_{statistic}" for output, statistics in self.summary.items() for statistic in statistics]

    def run_config(self) -> dict:
        """What a worker needs besides the point: plain data, picklable and JSON-able."""
        return {"stop_time": self.stop_time, "step": self.step, "timeout": self.timeout,
                "start_values": dict(self.start_values), "inputs": [dataclasses.asdict(s) for s in self.inputs],
                "summary": {k: list(v) for k, v in self.summary.items()}}

    def identity(self) -> dict:
        """What a stored result depends on besides its point: a database may take another spec only when this
        is equal (its points may then differ: a grid extended). Not the timeout: it limits runs, and changing
        it (``--timeout``) for a resumed study changes no result that finished."""
        identity = {"fmu": self.fmu.name, "stop_time": self.stop_time, "step": self.step,
                    "start_values": dict(self.start_values), "inputs": [dataclasses.asdict(s) for s in self.inputs],
                    "summary": {k: list(v) for k, v in self.summary.items()}, "swept": sorted(self.swept)}
        return json.loads(json.dumps(identity))  # as stored (tuples as lists): compared with a stored one

    def with_timeout(self, timeout) -> "StudySpec":
        """This spec with another per-run ``timeout`` (s), checked as the spec's own field is."""
        return dataclasses.replace(self, timeout=_number("--timeout", timeout, positive=True))

    def digest(self) -> str:
        """Hash of everything that decides the results (not the FMU's bytes: a rebuild keeps the study)."""
        canonical = json.dumps({"fmu": self.fmu.name, "config": self.run_config(), "sweep": self.sweep,
                                "points": [point_key(p) for p in self.points]}, sort_keys=True, default=repr)
        return hashlib.sha256(canonical.encode()).hexdigest()


def point_key(point: dict) -> str:
    """The canonical key of a parameter point (sorted names, exact float repr)."""
    return json.dumps({k: point[k] for k in sorted(point)}, sort_keys=True, separators=(",", ":"))


def _number(where: str, value, *, positive=False, minimum=None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SpecError(f"`{where}` must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise SpecError(f"`{where}` must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise SpecError(f"`{where}` must be >= {minimum:g}, got {value!r}")
    return float(value)


def _scalar(where: str, value):
    if isinstance(value, (bool, int, float, str)):
        return value
    raise SpecError(f"`{where}` must be a number, string or boolean, got {value!r}")


def resolve_fmu(value, base: Path) -> Path:
    """A built-in FMU name (in :func:`~stiffspring.locations.fmu_folder`) or a path relative to the spec file."""
    if not isinstance(value, str) or not value:
        raise SpecError(f"`fmu` must be a path or one of {', '.join(BUILT_IN_FMUS)}, got {value!r}")
    if value in BUILT_IN_FMUS:
        path = fmu_folder() / f"{value}.fmu"
        if not path.is_file():
            raise SpecError(f"`fmu` = {value!r}: the built-in FMU {path} is not built yet; run `stiffspring build` "
                            "(or `python build_fmu.py` in a checkout), or set STIFFSPRING_FMU_DIR")
        return path
    path = (base / value).resolve()
    if not path.is_file():
        raise SpecError(f"`fmu` = {value!r}: no such file {path} (paths are relative to the spec file)")
    return path


def _parse_input(name: str, value, base: Path) -> InputSignal:
    where = f"input.{name}"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return InputSignal(name, "constant", value=_number(where, value))
    if not isinstance(value, dict):
        raise SpecError(f"`{where}` must be a number, {{step_time, before, after}} or {{csv, column}}, got {value!r}")
    if set(value) == {"step_time", "before", "after"}:
        return InputSignal(name, "step", step_time=_number(f"{where}.step_time", value["step_time"]),
                           before=_number(f"{where}.before", value["before"]),
                           after=_number(f"{where}.after", value["after"]))
    if "csv" in value and set(value) <= {"csv", "column"}:
        path = (base / str(value["csv"])).resolve()
        column = value.get("column", name)
        try:
            with open(path, newline="") as handle:
                rows = list(csv.DictReader(handle))
        except OSError as error:
            raise SpecError(f"`{where}.csv` = {value['csv']!r}: cannot read {path}: {error.strerror}") from None
        if not rows or "time" not in rows[0] or column not in rows[0]:
            raise SpecError(f"`{where}.csv` = {value['csv']!r} needs columns 'time' and {column!r}")
        try:
            times = [float(r["time"]) for r in rows]
            values = [float(r[column]) for r in rows]
        except ValueError as error:
            raise SpecError(f"`{where}.csv` = {value['csv']!r}: {error}") from None
        if any(b < a for a, b in zip(times, times[1:])) or not all(map(math.isfinite, times + values)):
            raise SpecError(f"`{where}.csv` = {value['csv']!r}: times must be increasing and all values finite")
        return InputSignal(name, "table", times=tuple(times), values=tuple(values))
    raise SpecError(f"`{where}` has fields {sorted(value)}; expected step_time/before/after or csv/column")


def _sweep_values(where: str, values) -> list:
    if not isinstance(values, list) or not values:
        raise SpecError(f"`{where}` must be a non-empty list, got {values!r}")
    return [_scalar(f"{where}[{i}]", v) for i, v in enumerate(values)]


def _sampled(kind: str, table: dict) -> list[dict]:
    """Random or Latin-hypercube samples: ranges {min, max, log} and choices [a, b, ...]."""
    where = f"sweep.{kind}"
    samples = table.get("samples")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise SpecError(f"`{where}.samples` must be a positive integer, got {samples!r}")
    seed = table.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SpecError(f"`{where}.seed` must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(seed)
    columns = {}
    for name, spec in table.items():
        if name in ("samples", "seed"):
            continue
        if kind == "latin_hypercube":
            # one sample per stratum of [0, 1), strata shuffled independently per dimension
            unit = (rng.permutation(samples) + rng.random(samples)) / samples
        else:
            unit = rng.random(samples)
        if isinstance(spec, list):
            choices = _sweep_values(f"{where}.{name}", spec)
            columns[name] = [choices[min(int(u * len(choices)), len(choices) - 1)] for u in unit]
        elif isinstance(spec, dict) and {"min", "max"} <= set(spec) <= {"min", "max", "log"}:
            low = _number(f"{where}.{name}.min", spec["min"])
            high = _number(f"{where}.{name}.max", spec["max"])
            log = spec.get("log", False)
            if not isinstance(log, bool):
                raise SpecError(f"`{where}.{name}.log` must be true or false, got {log!r}")
            if high < low or (log and low <= 0):
                raise SpecError(f"`{where}.{name}`: need min <= max (and min > 0 with log = true), got {spec!r}")
            if log:
                columns[name] = [float(math.exp(math.log(low) + u * (math.log(high) - math.log(low)))) for u in unit]
            else:
                columns[name] = [float(low + u * (high - low)) for u in unit]
        else:
            raise SpecError(f"`{where}.{name}` must be {{min, max[, log]}} or a list of choices, got {spec!r}")
    if not columns:
        raise SpecError(f"`{where}` samples no parameter")
    return [{name: columns[name][i] for name in columns} for i in range(samples)]


def sweep_points(sweep: dict) -> list[dict]:
    """Every parameter point of the sweep tables (product of the kinds present, each in spec order)."""
    if not isinstance(sweep, dict) or not sweep:
        raise SpecError("`sweep` must have at least one of [sweep.grid], [sweep.list], [sweep.random], "
                        "[sweep.latin_hypercube]")
    unknown = set(sweep) - set(SWEEP_KINDS)
    if unknown:
        raise SpecError(f"unknown sweep kind(s) {sorted(unknown)}; valid: {', '.join(SWEEP_KINDS)}")
    factors = []
    seen = set()
    for kind in SWEEP_KINDS:
        table = sweep.get(kind)
        if table is None:
            continue
        if not isinstance(table, dict) or not table:
            raise SpecError(f"`sweep.{kind}` must be a table of parameters")
        names = [n for n in table if n not in ("samples", "seed")]
        clash = seen.intersection(names)
        if clash:
            raise SpecError(f"parameter(s) {sorted(clash)} swept twice (in `sweep.{kind}` and another sweep)")
        seen.update(names)
        if kind == "grid":
            axes = {n: _sweep_values(f"sweep.grid.{n}", v) for n, v in table.items()}
            factors.append([dict(zip(axes, combo)) for combo in itertools.product(*axes.values())])
        elif kind == "list":
            columns = {n: _sweep_values(f"sweep.list.{n}", v) for n, v in table.items()}
            lengths = {n: len(v) for n, v in columns.items()}
            if len(set(lengths.values())) != 1:
                raise SpecError(f"`sweep.list` lists must have equal lengths, got {lengths}")
            count = next(iter(lengths.values()))
            factors.append([{n: columns[n][i] for n in columns} for i in range(count)])
        else:
            factors.append(_sampled(kind, table))
    points = [dict(itertools.chain.from_iterable(part.items() for part in combo)) for combo in itertools.product(*factors)]
    keys = [point_key(p) for p in points]
    if len(set(keys)) != len(keys):
        raise SpecError("the sweep has duplicate parameter points")
    return points


def load_spec(path) -> StudySpec:
    """Parse and check the TOML spec at ``path``."""
    path = Path(path).resolve()
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as error:
        raise SpecError(f"cannot read the spec {path}: {error.strerror}") from None
    except tomllib.TOMLDecodeError as error:
        raise SpecError(f"the spec {path} is not valid TOML: {error}") from None
    return parse_spec(raw, path)


def spec_from_text(text: str, path) -> StudySpec:
    """The spec of TOML ``text`` as if read from ``path`` (a database keeps its spec's text and path)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise SpecError(f"the spec text stored for {path} is not valid TOML: {error}") from None
    return parse_spec(raw, Path(path))


def parse_spec(raw: dict, path: Path) -> StudySpec:
    unknown = set(raw) - TOP_LEVEL_KEYS
    if unknown:
        raise SpecError(f"unknown field(s) {sorted(unknown)} in the spec; valid: {', '.join(sorted(TOP_LEVEL_KEYS))}")
    for required in ("fmu", "stop_time", "step", "sweep", "summary"):
        if required not in raw:
            raise SpecError(f"the spec needs `{required}`")
    base = path.parent
    fmu = resolve_fmu(raw["fmu"], base)
    stop_time = _number("stop_time", raw["stop_time"], positive=True)
    step = _number("step", raw["step"], positive=True)
    if step > stop_time:
        raise SpecError(f"`step` = {step!r} is longer than `stop_time` = {stop_time!r}")
    timeout = _number("timeout", raw.get("timeout", DEFAULT_TIMEOUT), positive=True)
    start_values = raw.get("start_values", {})
    if not isinstance(start_values, dict):
        raise SpecError(f"`start_values` must be a table, got {start_values!r}")
    start_values = {k: _scalar(f"start_values.{k}", v) for k, v in start_values.items()}
    points = sweep_points(raw["sweep"])
    inputs_raw = raw.get("input", {})
    if not isinstance(inputs_raw, dict):
        raise SpecError(f"`input` must be a table, got {inputs_raw!r}")
    inputs = tuple(_parse_input(name, value, base) for name, value in inputs_raw.items())
    summary_raw = raw["summary"]
    if not isinstance(summary_raw, dict) or not summary_raw:
        raise SpecError("`summary` must name at least one output, e.g. constraint_error = [\"max\"]")
    summary = {}
    for output, statistics in summary_raw.items():
        if isinstance(statistics, str):
            statistics = [statistics]
        if not isinstance(statistics, list) or not statistics or any(s not in STATISTICS for s in statistics):
            raise SpecError(f"`summary.{output}` must list statistics from {', '.join(STATISTICS)}, got {statistics!r}")
        summary[output] = tuple(statistics)
    swept = set().union(*points) if points else set()
    overlap = swept & (set(start_values) | {s.name for s in inputs})
    if overlap:
        raise SpecError(f"{sorted(overlap)} both swept and fixed (in start_values or input)")
    spec = StudySpec(path, fmu, stop_time, step, timeout, start_values, raw["sweep"], inputs, summary, tuple(points))
    check_against_fmu(spec)
    return spec


def check_against_fmu(spec: StudySpec) -> None:
    """Every name the spec sets or summarises is a variable of the FMU with the right causality."""
    from fmpy import read_model_description

    try:
        description = read_model_description(str(spec.fmu))
    except Exception as error:  # fmpy raises several kinds for a broken archive
        raise SpecError(f"`fmu` = {str(spec.fmu)!r} is not a readable FMU: {error}") from None
    variables = {v.name: v for v in description.modelVariables}

    def need(where, name, causalities):
        variable = variables.get(name)
        if variable is None:
            raise SpecError(f"`{where}`: {name!r} is not a variable of {description.modelName}; "
                            f"its variables: {', '.join(variables)}")
        if variable.causality not in causalities:
            raise SpecError(f"`{where}`: {name!r} is a {variable.causality} of {description.modelName}, "
                            f"not a {' or '.join(causalities)}")

    def typed(where, name, value):
        """``value`` must fit the variable's FMI type (checked before anything runs)."""
        fmi_type = variables[name].type
        if fmi_type == "Real":
            fits = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif fmi_type == "Integer":
            fits = (isinstance(value, int) and not isinstance(value, bool)) or (
                isinstance(value, float) and value.is_integer())
        elif fmi_type == "Boolean":
            fits = isinstance(value, bool)
        else:
            fits = isinstance(value, str)
        if not fits:
            raise SpecError(f"`{where}` = {value!r}: {name!r} is a {fmi_type} variable of {description.modelName}"
                            + (" (an integral number)" if fmi_type == "Integer" else ""))

    for name, value in spec.start_values.items():
        need(f"start_values.{name}", name, ("parameter", "input"))
        typed(f"start_values.{name}", name, value)
    for name in spec.swept:
        need(f"sweep: {name}", name, ("parameter", "input"))
    for point in spec.points:
        for name, value in point.items():
            typed(f"sweep: {name}", name, value)
    for signal in spec.inputs:
        need(f"input.{signal.name}", signal.name, ("input",))
        if variables[signal.name].type != "Real":
            raise SpecError(f"`input.{signal.name}`: {signal.name!r} is a {variables[signal.name].type} input; "
                            "input signals drive Real inputs")
    for output in spec.summary:
        need(f"summary.{output}", output, ("output",))

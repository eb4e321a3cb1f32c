"""One run of a study, in a worker: the FMU driven over the communication grid, its outputs summarised.

Runs in a separate process (a local worker or a Dask worker): pythonfmu
instances share their process's interpreter and GIL, and a run that crashes
its FMU must only take its own process down. The FMU is unzipped once per
process (keyed by its SHA-256) and instantiated afresh for every run.

Inputs are held over each communication step at their value at the step's
start (zero-order hold, as co-simulation masters such as libcosim do);
times come from the step counter (``i * step``), the last step ends exactly
at ``stop_time``. Statistics are over the outputs at ``t = 0`` and after
every step: ``final``, ``max``, ``min``, ``max_abs``, ``rms``; a run that is not
``ok`` has none (a summary of the steps before a refusal is not the run's).

Python warnings raised during a run (numpy's overflow and the like, from the
FMU's Python code, which shares the worker's interpreter) are recorded with the
run in ``warnings`` and not printed: printed, every worker's copy went to the
coordinator's terminal through the inherited stderr and broke its progress bar.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import math
import shutil
import tempfile
import time
import warnings
from pathlib import Path

#: fmu digest -> unzipped directory, per process
_UNZIPPED: dict[str, str] = {}

# The slaves also report refusals through Python logging (for hosts that show no FMI
# log); here every message is in the FMI log, which goes into the results, so the
# copy on stderr would only scramble the progress bar.
logging.getLogger("stiffspring.fmu").addHandler(logging.NullHandler())
logging.getLogger("stiffspring.fmu").propagate = False


#: Distinct warnings kept per run (each with its count), and the characters of the text kept.
MAX_WARNINGS = 10
MAX_WARNINGS_TEXT = 2000


def file_digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _unzipped(digest: str, fmu_path: str | None = None, fmu_bytes: bytes | None = None) -> str:
    directory = _UNZIPPED.get(digest)
    if directory is None:
        from fmpy import extract

        scratch = tempfile.mkdtemp(prefix="stiffspring-study-")
        atexit.register(shutil.rmtree, scratch, True)
        if fmu_bytes is not None:
            fmu_path = str(Path(scratch) / "model.fmu")
            Path(fmu_path).write_bytes(fmu_bytes)
        directory = _UNZIPPED[digest] = extract(fmu_path, unzipdir=str(Path(scratch) / "unzipped"))
    return directory


class _Refused(Exception):
    """The FMU refused the run's values (its message is the run's)."""


def summarise(samples: dict[str, list[float]], summary: dict[str, list[str]]) -> dict[str, float]:
    values = {}
    for output, statistics in summary.items():
        series = samples[output]
        for statistic in statistics:
            if statistic == "final":
                value = series[-1]
            elif statistic == "max":
                value = max(series)
            elif statistic == "min":
                value = min(series)
            elif statistic == "max_abs":
                value = max(abs(x) for x in series)
            else:  # rms
                value = math.sqrt(math.fsum(x * x for x in series) / len(series))
            values[f"{output}_{statistic}"] = float(value)
    return values


def warnings_text(caught) -> str:
    """The distinct warnings of ``caught`` (``warnings.WarningMessage``), one line each with its count, in the
    order first seen: ``RuntimeWarning: overflow encountered in multiply (system.py:120) x3``."""
    counts: dict[str, int] = {}
    for warning in caught:
        line = f"{warning.category.__name__}: {warning.message} ({Path(warning.filename).name}:{warning.lineno})"
        counts[line] = counts.get(line, 0) + 1
    lines = [line + (f" x{count}" if count > 1 else "") for line, count in list(counts.items())[:MAX_WARNINGS]]
    if len(counts) > MAX_WARNINGS:
        lines.append(f"... and {len(counts) - MAX_WARNINGS} other warnings")
    return "\n".join(lines)[:MAX_WARNINGS_TEXT]


def _plain(text: str, fmu) -> str:
    """``text`` without the instance's unique name (``study#1234.0``), so that runs refused alike read alike."""
    return text.replace(fmu.instance_name, fmu.instance_name.split("#")[0])


def try_values(digest: str, fmu_path: str, trials: list[dict]) -> list[str | None]:
    """Instantiate and initialize the FMU once per start-value set of ``trials`` (no step taken); for each, the
    FMU's refusal message, or None when it accepted the values. Raises what the host raises (an FMU that
    cannot be loaded at all)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a trial's numbers are not kept; its warnings would only be noise
        return [_try_once(digest, fmu_path, start_values) for start_values in trials]


def _try_once(digest: str, fmu_path: str, start_values: dict) -> str | None:
    from .fmu_host import HostedFMU

    fmu = HostedFMU(_unzipped(digest, fmu_path), instance_name="trial")
    try:
        fmu.initialize(start_values)
        return _plain(fmu.refusals[0], fmu) if fmu.refusals else None
    except Exception as error:  # a setter that raises: the value did not reach the FMU
        return f"{type(error).__name__}: {error}"
    finally:
        try:
            fmu.close()
        except Exception:  # the verdict is what matters; the instance is gone either way
            pass


#: A run reports how far it got at most this often (s): the coordinator's bar then moves within long runs.
PROGRESS_INTERVAL = 1.0


def run_point(digest: str, point: dict, config: dict, *, fmu_path: str | None = None,
              fmu_bytes: bytes | None = None, progress=None) -> dict:
    """Run one parameter point; never raises. Returns ``status`` (ok, failed, timeout, error), ``message``,
    ``run_time`` (s), ``stopped_at`` (s), ``summaries`` (empty unless ok) and ``warnings`` (text).

    ``progress(fraction)``, where given, is called with the fraction of the stop time reached, at most
    every ``config["progress_interval"]`` s (default :data:`PROGRESS_INTERVAL`); an error in it is ignored.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # every one recorded (counted), none printed
        result = _run_point(digest, point, config, fmu_path=fmu_path, fmu_bytes=fmu_bytes, progress=progress)
    result["warnings"] = warnings_text(caught)
    return result


def _run_point(digest: str, point: dict, config: dict, *, fmu_path: str | None, fmu_bytes: bytes | None,
               progress=None) -> dict:
    from integrator import substep_count

    from .fmu_host import HostedFMU
    from .spec import InputSignal

    started = time.perf_counter()
    samples: dict[str, list[float]] = {output: [] for output in config["summary"]}
    status, message, stopped_at = "ok", "", 0.0
    fmu = None
    try:
        fmu = HostedFMU(_unzipped(digest, fmu_path, fmu_bytes), instance_name="study")
        signals = [InputSignal(**fields) for fields in config["inputs"]]
        start_values = {**config["start_values"], **point}
        start_values.update({s.name: s.at(0.0) for s in signals})
        fmu.initialize(start_values)
        if fmu.refusals:  # the slave refuses a parameter at initialization by logging it (then every step)
            refusal = _plain(fmu.refusals[0], fmu)
            raise _Refused(refusal if "initialization" in refusal else f"initialization refused: {refusal}")

        def sample():
            for output in samples:
                samples[output].append(float(fmu.get(output)))

        sample()
        stop_time, step = config["stop_time"], config["step"]
        # counted as the library counts substeps: a stop time within round-off of a
        # whole number of steps takes that number, not one more of a sliver
        n_steps = substep_count(stop_time, step)
        interval = config.get("progress_interval", PROGRESS_INTERVAL)
        reported = time.perf_counter()
        for i in range(n_steps):
            t0 = fmu.time  # the host's: where the previous step ended, on the grid
            t1 = stop_time if i == n_steps - 1 else (i + 1) * step
            for signal in signals:
                fmu.set(signal.name, signal.at(t0))
            if not fmu.step_to(t1):
                status = "failed"
                reason = fmu.refusals[-1] if fmu.refusals else f"fmi2DoStep returned status {fmu.last_status}"
                message = f"step at t = {t0:g} s refused: {_plain(reason, fmu)}"
                break
            stopped_at = t1
            sample()
            if progress is not None and i < n_steps - 1 and time.perf_counter() - reported >= interval:
                reported = time.perf_counter()
                try:
                    progress(t1 / stop_time)
                except Exception:  # (the coordinator gone or slow: the run goes on)
                    pass
            if time.perf_counter() - started > config["timeout"]:
                status = "timeout"
                message = (f"stopped at t = {t1:g} s after {time.perf_counter() - started:.1f} s (timeout "
                           f"{config['timeout']:g} s per run: `timeout` in the spec or --timeout)")
                break
    except _Refused as refusal:
        status, message = "failed", str(refusal)
    except Exception as error:  # a run's failure is a result, never the study's end
        status, message = "error", f"{type(error).__name__}: {error}"
    finally:
        if fmu is not None:
            if status == "ok" and fmu.warnings:
                message = f"warning: {_plain(fmu.warnings[0], fmu)}"
            try:
                fmu.close()
            except Exception:  # the run's result is kept; the instance is gone either way
                pass
    # A failed run's statistics would be of the steps before the refusal (or of the outputs' start values,
    # 0.0, when initialization was refused): numbers that look like results. None is stored instead.
    summaries = summarise(samples, config["summary"]) if status == "ok" and all(samples.values()) else {}
    return {"status": status, "message": message[:2000], "run_time": time.perf_counter() - started,
            "stopped_at": stopped_at, "summaries": summaries}

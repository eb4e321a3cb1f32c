"""One run of a study, in a worker: the FMU driven over the communication grid, its outputs summarised.

Runs in a separate process (a local worker or a Dask worker): pythonfmu
instances share their process's interpreter and GIL, and a run that crashes
its FMU must only take its own process down. The FMU is unzipped once per
process (keyed by its SHA-256) and instantiated afresh for every run.

Inputs are held over each communication step at their value at the step's
start (zero-order hold, as co-simulation masters such as libcosim do);
times come from the step counter (``i * step``), the last step ends exactly
at ``stop_time``. Statistics are over the outputs at ``t = 0`` and after
every step: ``final``, ``max``, ``min``, ``max_abs``, ``rms``.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import math
import shutil
import tempfile
import time
from pathlib import Path

#: fmu digest -> unzipped directory, per process
_UNZIPPED: dict[str, str] = {}

# The slaves also report refusals through Python logging (for hosts that show no FMI
# log); here every message is in the FMI log, which goes into the results, so the
# copy on stderr would only scramble the progress bar.
logging.getLogger("stiffspring.fmu").addHandler(logging.NullHandler())
logging.getLogger("stiffspring.fmu").propagate = False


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


def run_point(digest: str, point: dict, config: dict, *, fmu_path: str | None = None,
              fmu_bytes: bytes | None = None) -> dict:
    """Run one parameter point; never raises. Returns ``status`` (ok, failed, timeout, error), ``message``,
    ``run_time`` (s), ``stopped_at`` (s) and ``summaries``."""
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

        def sample():
            for output in samples:
                samples[output].append(float(fmu.get(output)))

        sample()
        stop_time, step = config["stop_time"], config["step"]
        # counted as the library counts substeps: a stop time within round-off of a
        # whole number of steps takes that number, not one more of a sliver
        n_steps = substep_count(stop_time, step)
        for i in range(n_steps):
            t0 = fmu.time  # the host's: where the previous step ended, on the grid
            t1 = stop_time if i == n_steps - 1 else (i + 1) * step
            for signal in signals:
                fmu.set(signal.name, signal.at(t0))
            if not fmu.step_to(t1):
                status = "failed"
                reason = fmu.refusals[-1] if fmu.refusals else f"fmi2DoStep returned status {fmu.last_status}"
                message = f"step at t = {t0:g} s refused: {reason}"
                break
            stopped_at = t1
            sample()
            if time.perf_counter() - started > config["timeout"]:
                status = "timeout"
                message = f"stopped at t = {t1:g} s after {time.perf_counter() - started:.1f} s (timeout {config['timeout']:g} s)"
                break
    except Exception as error:  # a run's failure is a result, never the study's end
        status, message = "error", f"{type(error).__name__}: {error}"
    finally:
        if fmu is not None:
            if status == "ok" and fmu.warnings:
                message = f"warning: {fmu.warnings[0]}"
            try:
                fmu.close()
            except Exception:  # the run's result is kept; the instance is gone either way
                pass
    summaries = summarise(samples, config["summary"]) if all(samples.values()) else {}
    return {"status": status, "message": message[:2000], "run_time": time.perf_counter() - started,
            "stopped_at": stopped_at, "summaries": summaries}

"""What every benchmark script shares: the machine line and the JSON output."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path


def machine() -> str:
    """The machine the figures were measured on, as the docs tables name it."""
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1))


def median_time(function, repeats: int) -> float:
    """Median seconds of ``repeats`` calls of ``function`` after one warm-up call."""
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)

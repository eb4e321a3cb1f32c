"""Short but real runs of the benchmark scripts: they run end to end and write complete results.

Speed itself is never asserted here (shared, noisy machines); the full runs are in the README.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(script, *args, timeout=600):
    completed = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True,
                               text=True, timeout=timeout)
    assert completed.returncode == 0, completed.stderr[-3000:]
    return completed.stdout


def test_fmu_overhead_benchmark_runs_and_reports_every_ratio(tmp_path):
    out = tmp_path / "fmu.json"
    stdout = run("fmu_overhead.py", "--repeats", "1", "--steps", "400", "--out", str(out))
    result = json.loads(out.read_text())
    names = [b["name"] for b in result["benchmarks"]]
    assert len(names) == 6 and any("no-op" in n for n in names) and any("1000 vs 1" in n for n in names)
    assert all(math.isfinite(b["ratio"]) and b["ratio"] > 0 for b in result["benchmarks"])
    assert "ratio" in stdout and result["machine"]


def test_cloth_benchmark_runs_and_reports_every_column(tmp_path):
    out = tmp_path / "cloth.json"
    run("cloth_scaling.py", "--widths", "6", "12", "--steps", "1", "--out", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [r["particles"] for r in rows] == [36, 144]
    for key in ("step_seconds", "assembly_seconds", "spmv_seconds", "solve_seconds", "baseline_step_seconds"):
        assert all(math.isfinite(r[key]) and r[key] > 0 for r in rows), key
    assert "growth_vs_particle_ratio" in rows[1]

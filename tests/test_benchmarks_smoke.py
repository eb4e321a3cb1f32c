"""Short but real runs of the benchmark scripts: they run end to end and write complete results.

Speed itself is never asserted here (shared, noisy machines); the full runs are in docs/benchmarks.md and docs/methods.md.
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
    for key in ("step_seconds_equal", "step_seconds_default", "assembly_seconds", "spmv_seconds",
                "baseline_step_seconds"):
        assert all(math.isfinite(r[key]) and r[key] > 0 for r in rows), key
    assert "growth_vs_particle_ratio" in rows[1] and "growth_vs_particle_ratio_overall" in rows[1]


def test_work_precision_benchmark_runs_and_reports_every_scene_and_goal(tmp_path):
    stdout = run("work_precision.py", "--quick", "--repeats", "1", "--budget", "0.2", "--out-dir", str(tmp_path))
    result = json.loads((tmp_path / "work_precision.json").read_text())
    for picture in ("work_precision.png", "work_precision_few.png", "work_precision_summary.png"):
        assert (tmp_path / picture).stat().st_size > 10_000, picture
    scenes = {s["name"]: s for s in result["scenes"]}
    assert len(scenes) == 5 and "chain:10" in scenes and result["machine"]
    for scene in scenes.values():
        families = {p["family"] for p in scene["points"]}
        # the numpy path as a family of its own where the scene would step compiled (mass-spring scenes)
        compiled_scene = scene["name"].startswith(("chain", "cloth"))
        expected = {"ours", "peer", "compiled peer"} | ({"ours, numpy"} if compiled_scene else set())
        assert families == expected, scene["name"]
        contestants = {p["contestant"] for p in scene["points"]}
        assert {"cvode BDF band", "cvode Adams band", "scipy Radau", "scipy BDF", "scipy LSODA", "scipy DOP853",
                "compiled cvode BDF band", "compiled cvode Adams band", "sdirk2", "sdirk2/adaptive", "bdf2",
                "extrapolated_euler/order4", "extrapolated_euler/order6"} <= contestants, scene["name"]
        # every family finished at least one run, with sane errors
        finished = [p for p in scene["points"] if "seconds" in p]
        assert {p["family"] for p in finished} == expected, scene["name"]
        assert all(p["seconds"] > 0 and p["max_error"] >= p["final_error"] >= 0 for p in finished)
        # the compiled kernels were checked against the library
        assert scene["compiled_check"]["rhs"] <= 1e-12 and scene["compiled_check"]["jacobian"] <= 1e-12
        # one comparison row per error level, naming the best of each family where one reached it
        assert [row["level"] for row in scene["comparison"]] == [1e-2, 1e-4, 1e-6]
        for row in scene["comparison"]:
            assert {"best_ours", "best_numpy", "best_peer", "best_compiled", "peer_over_ours", "compiled_over_ours",
                    "peer_over_numpy"} <= set(row)
    # the numerical reference agrees with its check far below the smallest error level
    assert all(s["reference_vs_dop853"] < 1e-8 for s in scenes.values() if s["reference_vs_dop853"] is not None)
    goals = {(g["scene"], g["goal"]) for g in result["goals"]}
    for level in ("0.01", "0.0001", "1e-06"):
        assert ("chain:10", f"(a) numpy path >= best Python-side peer at {level}") in goals
        assert ("chain:10", f"(b) best of ours >= 2x best compiled peer at {level}") in goals
    assert "## comparison" in stdout and "## goals" in stdout and "peer/ours" in stdout


def test_stability_map_benchmark_writes_a_map_for_every_method(tmp_path):
    run("stability_map.py", "--points", "6", "--steps", "30", "--out-dir", str(tmp_path))
    result = json.loads((tmp_path / "stability_map.json").read_text())
    assert (tmp_path / "stability_map.png").stat().st_size > 10_000
    methods = {(m["method"], m["order"]) for m in result["maps"]}
    assert ("trapezoidal", 2) in methods and ("symplectic_euler", 2) in methods and ("symplectic_euler", 1) not in methods
    by_method = {(m["method"], m["order"]): m["blow_ups"] for m in result["maps"]}
    assert by_method[("implicit_euler", 2)] == 0 and by_method[("explicit_euler", 1)] > 0


def test_study_benchmark_runs_and_reports_both_ratios(tmp_path, particle_fmu):
    out = tmp_path / "study.json"
    stdout = run("study_scaling.py", "--runs", "6", "--run-seconds", "0.02", "--overhead-runs", "2",
                 "--fmu", str(particle_fmu), "--out", str(out))
    result = json.loads(out.read_text())
    assert result["parallel"]["runs"] == 6 and result["parallel"]["ratio"] > 0
    assert math.isfinite(result["overhead"]["ratio"]) and result["overhead"]["run_seconds_in_process"] > 0
    assert "goal <= 0.6" in stdout and "goal <= 20%" in stdout


def test_lti_power_benchmark_reports_every_scene(tmp_path):
    out = tmp_path / "lti.json"
    run("lti_power.py", "--particles", "10", "30", "--substeps", "600", "--out", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [r["path"] for r in rows] == ["lti_power", "lti_power"]
    assert all(r["max_difference"] < 1e-9 and r["ratio"] > 0 for r in rows)

"""Short but real runs of the benchmark scripts: they run end to end and write complete results.

Speed itself is never asserted here (shared, noisy machines); the full runs are in docs/benchmarks.md and docs/methods.md.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from integrator import METHODS

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.stability_map import CLASSES, Trajectory, classify  # noqa: E402

LEVELS = ("0.01", "0.0001", "1e-06")
OLD_SCENES = ("decay", "particle1", "particle2", "chain:10", "cloth:4")  # --quick's keys before issue 22
STIFF_SCENES = ("hanging_chain", "stiff_particle", "stiff_cloth")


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
    run("cloth_scaling.py", "--widths", "6", "12", "32", "--steps", "1", "--out", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [r["particles"] for r in rows] == [36, 144, 1024]
    assert rows[-1]["path_default"].startswith("cg_amg")  # (the multigrid's assembly measured too)
    for key in ("step_seconds_equal", "step_seconds_default", "assembly_seconds", "spmv_seconds",
                "baseline_step_seconds", "handle_error_ours", "handle_error_baseline"):
        assert all(math.isfinite(r[key]) and r[key] > 0 for r in rows), key
    assert all(r["baseline_cg_iterations"] > 0 and r["redone_default"] >= 0 for r in rows)
    assert "growth_vs_particle_ratio" in rows[1] and "growth_vs_particle_ratio_overall" in rows[-1]


def work_precision(tmp_path, *args, budget="0.2"):
    """A --quick run of work_precision.py: its stdout and its JSON's scenes by name (the pictures checked)."""
    stdout = run("work_precision.py", "--quick", "--repeats", "1", "--budget", budget, "--out-dir", str(tmp_path),
                 *args)
    result = json.loads((tmp_path / "work_precision.json").read_text())
    for picture in ("work_precision.png", "work_precision_few.png", "work_precision_summary.png"):
        assert (tmp_path / picture).stat().st_size > 10_000, picture
    assert result["machine"] and "## comparison" in stdout and "## goals" in stdout and "peer/ours" in stdout
    return stdout, result, {s["name"]: s for s in result["scenes"]}


def check_work_precision_scene(scene):
    """Every family ran and finished, the kernels and the reference were checked, every comparison column is there."""
    families = {p["family"] for p in scene["points"]}
    # the numpy path as a family of its own where the scene would step compiled: the mass-spring scenes, which
    # are those without a closed form (and so with a numerical reference)
    compiled_scene = scene["reference"] != "analytic"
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
    # runs of ours say how many steps their method redid
    assert all(isinstance(p["rejected_steps"], int) for p in finished if p["family"].startswith("ours"))
    # the compiled kernels were checked against the library
    assert scene["compiled_check"]["rhs"] <= 1e-12 and scene["compiled_check"]["jacobian"] <= 1e-12
    # the numerical reference agrees with its check far below the smallest error level
    assert scene["reference_discrepancy"] is None or scene["reference_discrepancy"] < 1e-8, scene["name"]
    # one comparison row per error level, naming the best of each family and kind where one reached it
    assert [row["level"] for row in scene["comparison"]] == [1e-2, 1e-4, 1e-6]
    for row in scene["comparison"]:
        assert {"best_ours", "best_numpy", "best_peer", "best_compiled", "peer_over_ours", "compiled_over_ours",
                "peer_over_numpy", "best_implicit", "implicit_seconds", "best_explicit", "explicit_seconds",
                "explicit_over_implicit", "compiled_over_implicit"} <= set(row)


def check_stiff_goals(result, stdout, scenes):
    """Issue 22's goals (c) and (d) at every level of every stiff scene, and the table and summary printed."""
    goals = {(g["scene"], g["goal"]): g for g in result["goals"]}
    for name in scenes:
        for level in LEVELS:
            assert goals[name, f"(c) best implicit of ours faster than best explicit at {level}"]["relation"] == ">"
            assert goals[name, f"(d) best implicit of ours <= 1/3 of compiled CVODE at {level}"]["target"] == 3.0
        assert f"{name}: issue 22's goals " in stdout
    assert "## implicit against explicit" in stdout and "expl/impl" in stdout and "cvode/impl" in stdout


def test_work_precision_benchmark_runs_and_reports_every_scene_and_goal(tmp_path):
    stdout, result, scenes = work_precision(tmp_path, "--scenes", *OLD_SCENES)
    assert len(scenes) == 5 and "chain:10" in scenes
    for scene in scenes.values():
        check_work_precision_scene(scene)
    goals = {(g["scene"], g["goal"]) for g in result["goals"]}
    for level in LEVELS:
        assert ("chain:10", f"(a) numpy path >= best Python-side peer at {level}") in goals
        assert ("chain:10", f"(b) best of ours >= 2x best compiled peer at {level}") in goals


def test_work_precision_stiff_scenes_measure_the_handle_and_issue_22s_goals(tmp_path):
    stdout, result, scenes = work_precision(tmp_path, "--scenes", "hanging_chain", "stiff_particle", budget="0.05")
    assert set(scenes) == {"hanging_chain", "stiff_particle"}
    for scene in scenes.values():
        check_work_precision_scene(scene)
        assert scene["error_on"] == "handle position" and scene["stiff"] and scene["outputs"] == 4
    assert scenes["hanging_chain"]["reference"].startswith("scipy DOP853")
    assert scenes["hanging_chain"]["reference_check"].startswith("compiled CVODE BDF")
    # the particle has a closed form: its implicit / explicit comparison is between stepwise runs
    for row in scenes["stiff_particle"]["comparison"]:
        assert all(row[key] is None or row[key].endswith("/stepwise") for key in ("best_implicit", "best_explicit"))
    check_stiff_goals(result, stdout, scenes)


def test_work_precision_large_cloth_runs_ours_only_against_its_own_reference(tmp_path):
    # --quick's large cloth is cloth:20 over 0.1 s: the same contest as cloth:100's, no peers
    stdout, result, scenes = work_precision(tmp_path, "--scenes", "large_cloth")
    scene = scenes["large_cloth"]
    assert scene["states"] == 2 * 3 * 400 and scene["error_on"] == "handle position" and scene["outputs"] == 2
    assert {p["contestant"] for p in scene["points"]} == {"implicit_euler", "rosenbrock", "esdirk4",
                                                          "symplectic_euler", "dopri5", "dopri5/adaptive"}
    assert {p["family"] for p in scene["points"]} == {"ours"} and not scene["contest"]["peers"]
    finished = [p for p in scene["points"] if "seconds" in p]
    assert finished and all(isinstance(p["rejected_steps"], int) for p in finished)
    assert scene["reference"].startswith("scipy DOP853") and "dopri5" in scene["reference_check"]
    assert scene["reference_discrepancy"] < 1e-8
    # the right-hand side kernel (the reference's) checked; the Jacobian's serves CVODE only, which does not run
    assert scene["compiled_check"]["rhs"] <= 1e-12 and scene["compiled_check"]["jacobian"] is None
    assert any(row["best_ours"] for row in scene["comparison"])
    # (c) at every level; not (d), which would count as met against a CVODE that did not run
    measured = {g["goal"].rsplit(" at ", 1)[0] for g in result["goals"] if g["scene"] == "large_cloth"}
    assert measured == {"(c) best implicit of ours faster than best explicit"}


@pytest.mark.slow
def test_work_precision_quick_runs_every_scene_and_every_goal(tmp_path):
    stdout, result, scenes = work_precision(tmp_path)
    assert set(scenes) == {"decay, k=1e4", "particle, 1st order, k=1e6", "particle, 2nd order, k=1e6", "chain:10",
                           "cloth:4", *STIFF_SCENES}  # not the large cloth: only when named
    for scene in scenes.values():
        check_work_precision_scene(scene)
    assert scenes["stiff_cloth"]["states"] == 2 * 3 * 64 and scenes["stiff_cloth"]["error_on"] == "handle position"
    check_stiff_goals(result, stdout, STIFF_SCENES)


def test_stability_map_benchmark_writes_a_map_for_every_method(tmp_path):
    run("stability_map.py", "--panels", "linear", "--points", "6", "--steps", "30", "--out-dir", str(tmp_path))
    result = json.loads((tmp_path / "stability_map.json").read_text())
    assert (tmp_path / "stability_map.png").stat().st_size > 10_000
    methods = {(m["method"], m["order"]) for m in result["maps"]}
    assert ("trapezoidal", 2) in methods and ("symplectic_euler", 2) in methods and ("symplectic_euler", 1) not in methods
    by_method = {(m["method"], m["order"]): m["blow_ups"] for m in result["maps"]}
    assert by_method[("implicit_euler", 2)] == 0 and by_method[("explicit_euler", 1)] > 0


def nonlinear_panel(tmp_path, *args):
    """A run of the nonlinear panel: its stdout and the JSON's panel (the picture checked)."""
    stdout = run("stability_map.py", "--panels", "nonlinear", "--out-dir", str(tmp_path), *args)
    assert (tmp_path / "stability_map_nonlinear.png").stat().st_size > 10_000
    return stdout, json.loads((tmp_path / "stability_map.json").read_text())["nonlinear"]


def check_nonlinear_panel(stdout, panel, steps):
    """A class for every method and step on both scenes, the measures behind it, and the grid printed."""
    assert tuple(panel["classes"]) == CLASSES and panel["methods"] == list(METHODS) and panel["h"] == steps
    assert [scene["scene"] for scene in panel["scenes"]] == ["hanging_chain", "falling_cloth"]
    for scene in panel["scenes"]:
        assert scene["excursion"] > 0 and scene["reference_max_strain"] > 0
        assert scene["reference_discrepancy"] < 1e-3 * panel["handle_fraction"] * scene["excursion"]
        cells = {(c["method"], c["h"]): c for c in scene["cells"]}
        assert set(cells) == {(m, h) for m in METHODS for h in steps}
        for cell in cells.values():
            assert cell["class"] in CLASSES
            if cell["class"] in ("refused", "crashed"):
                assert cell["message"]
            else:
                assert {"handle_error", "handle_error_fraction", "max_strain", "strain_ratio",
                        "rejected_steps"} <= set(cell)
                assert (cell["rejected_steps"] > 0) == (cell["class"] == "redone") or cell["class"] == "wrong"
        # a tight step of RODAS4 is right: the classifier does not call a right run wrong
        assert cells["rosenbrock", min(steps)]["class"] in ("physical", "redone"), scene["scene"]
        print_line = next(line for line in stdout.splitlines() if line.startswith("rosenbrock"))
        assert len(print_line.split()) == 1 + len(steps)
    assert "hanging chain of 20" in stdout and "falling cloth:10" in stdout


def test_stability_map_nonlinear_panel_classifies_every_method_and_step(tmp_path):
    stdout, panel = nonlinear_panel(tmp_path, "--seconds", "0.05", "--h", "0.05", "0.001")
    check_nonlinear_panel(stdout, panel, [0.05, 0.001])


@pytest.mark.slow
def test_stability_map_nonlinear_panel_at_full_length(tmp_path):
    stdout, panel = nonlinear_panel(tmp_path)
    check_nonlinear_panel(stdout, panel, panel["h"])
    assert len(panel["h"]) == 7 and panel["h"][0] == 0.05 and panel["seconds"] == 0.5


def reference_trajectory():
    handle = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]])  # an excursion of 1 m
    return Trajectory(handle, np.array([1e-4, 2e-4, 1e-4]))


@pytest.mark.parametrize(("offset", "strain", "rejected", "expected"), [
    (0.0, 2e-4, 0, "physical"),
    (0.099, 1.99e-3, 0, "physical"),   # just inside both margins: 10% of the excursion, 10x the strain
    (0.0, 2e-4, 3, "redone"),
    (0.101, 2e-4, 0, "wrong"),         # the handle too far off
    (0.0, 2.01e-3, 0, "wrong"),        # stretched too far
    (0.0, 2.01e-3, 3, "wrong"),        # redone but still wrong
    (math.nan, 2e-4, 0, "wrong"),      # non-finite: never physical
])
def test_nonlinear_classes_follow_the_documented_margins(offset, strain, rejected, expected):
    reference = reference_trajectory()
    run_ = Trajectory(reference.handle + np.array([0.0, offset, 0.0]), np.array([1e-4, strain, 1e-4]), rejected)
    assert classify(run_, reference)["class"] == expected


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


def test_compiled_stepping_benchmark_reports_the_substep_and_the_fixed_cost(tmp_path):
    out = tmp_path / "compiled.json"
    stdout = run("compiled_stepping.py", "--particles", "20", "--repeats", "1", "--skip-cold", "--out", str(out))
    result = json.loads(out.read_text())
    assert result["minimal_vs_library_max_difference"] < 1e-9  # the minimal kernel takes the same steps
    steps = result["fmu_step_seconds"]
    assert steps["one_substep"] > 0 and steps["100_substeps"] > steps["one_substep"]
    assert math.isfinite(steps["fixed"]) and result["fmu_over_minimal"] > 0
    # (the FMU's kernels are this process's, so their calls were timed)
    assert 0 < steps["one_substep_outside_the_kernel"] < steps["one_substep_kernel_timed"]
    assert "fixed cost" in stdout and "goals:" in stdout


def test_parallel_instances_benchmark_times_one_and_two_instances(tmp_path):
    out = tmp_path / "parallel.json"
    stdout = run("parallel_instances.py", "--scene", "chain:30", "--steps", "2", "--repeats", "1", "--out", str(out))
    result = json.loads(out.read_text())
    assert result["seconds"]["2"] > 0 and result["seconds"]["1"] > 0 and math.isfinite(result["ratio"])
    assert result["threaded_seconds"]["2"] > 0 and math.isfinite(result["threaded_ratio"])
    assert "goal <= 0.6" in stdout and "a thread per instance" in stdout


def test_work_units_benchmark_runs_and_prices_every_path(tmp_path):
    out = tmp_path / "units.json"
    stdout = run("work_units.py", "--quick", "--repeats", "1", "--out", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert {row["path"] for row in rows} >= {"compiled_cg", "cg"} and len(rows) == 5
    assert any("tol" in row["method"] for row in rows)  # (an adaptive row)
    assert all(row["units"] > 0 and math.isfinite(row["us_per_unit"]) for row in rows)
    assert "slowest / fastest unit" in stdout


def test_step_cost_benchmark_reports_every_scene_and_stiffness(tmp_path):
    out = tmp_path / "cost.json"
    stdout = run("step_cost.py", "--scenes", "chain:10", "cloth:4", "--stiffness", "1e2", "1e6", "--steps", "1",
                 "--json", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [(row["scene"], row["k"]) for row in rows] == [("chain:10", 1e2), ("chain:10", 1e6), ("cloth:4", 1e2),
                                                          ("cloth:4", 1e6)]
    assert all(row["seconds"] > 0 and row["path"] for row in rows)
    assert stdout.count("| `") == 4

"""Two scenes joined by ports (issue 23): a hanging chain cut in two, its halves coupled through a force port
and a motion port, follows the whole chain at first order in the communication step, and stays stable up to
a step of about sqrt(m / k) of the particle and spring at the cut (benchmarks/coupled_join.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.coupled_join import (CUT, INTERNAL_STEP, MASS, N, chain_scenes, error, joined_run,  # noqa: E402
                                     largest_stable_step, slaves, whole_run)


@pytest.fixture(scope="module")
def soft(tmp_path_factory):
    classes = slaves(1e2, tmp_path_factory.mktemp("join"))
    return classes, whole_run(classes, 1.0, INTERNAL_STEP)


def test_the_halves_are_the_whole_chain_cut_at_one_particle():
    scenes = chain_scenes(1e3)
    whole, upper, lower = (scenes[name]["particles"] for name in ("whole", "upper", "lower"))
    assert len(upper["position"]) + len(lower["position"]) == N + 1  # (the cut particle, and its copy)
    assert upper["position"][-1] == lower["position"][0] == whole["position"][CUT]
    assert lower["mass"][0] == 0.0  # (the copy is the motion port's: its mass is the upper half's)


def test_the_joined_chain_follows_the_whole_chain_at_first_order(soft):
    classes, reference = soft
    steps = np.array([2e-3, 4e-3, 8e-3])
    errors = np.array([error(classes, step, reference) for step in steps])
    order = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert 0.8 < order < 1.2, (errors, order)
    assert errors[0] < 5e-3  # (m, the end swinging by about 0.5 m)


def test_a_step_of_one_internal_step_joins_the_halves_closely(soft):
    classes, reference = soft
    assert error(classes, INTERNAL_STEP, reference) < 1e-3


def test_the_joined_chain_is_stable_up_to_about_sqrt_m_over_k(tmp_path):
    classes = slaves(1e3, tmp_path)
    reference = whole_run(classes, 2.0, INTERNAL_STEP)
    largest = largest_stable_step(classes, reference)
    assert 0.5 * np.sqrt(MASS / 1e3) <= largest <= 1.5 * np.sqrt(MASS / 1e3)


def test_past_its_stable_step_the_pair_grows_without_bound(tmp_path):
    """What the table of docs/ports.md shows: each FMU's step is right for its inputs, the coupling is not."""
    classes = slaves(1e3, tmp_path)
    joined = joined_run(classes, 2.0, 0.016)
    assert joined is None or not np.all(np.abs(joined) < 1e3)


def test_the_benchmark_prints_a_row_per_stiffness():
    import subprocess

    completed = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "coupled_join.py"), "--stiffness", "1e2",
                                "3e2", "--seconds", "0.3"], capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-2000:]
    rows = [line for line in completed.stdout.splitlines() if line.strip().startswith(("1e+02", "3e+02"))]
    assert len(rows) == 2 and all(len(row.split()) == 8 for row in rows)

"""The Python snippets of the README and the docs/ pages run as written (against freshly built FMUs)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SNIPPETS = [snippet for page in PAGES for snippet in re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)]


@pytest.fixture(scope="module")
def workdir(fmu_dir, tmp_path_factory) -> Path:
    """A folder laid out like the repository after `python build_fmu.py`."""
    work = tmp_path_factory.mktemp("readme")
    shutil.copytree(fmu_dir, work / "dist")
    shutil.copytree(ROOT / "pipelines", work / "pipelines")
    return work


def test_the_readme_has_python_snippets():
    assert len(SNIPPETS) >= 4


NUMBER = r"-?\d+(?:\.\d*)?(?:e[-+]?\d+)?"


def promise(snippet: str):
    """What the comment on a snippet's last ``print`` promises: ("<=", bound), ("~", values) or None.

    ``# <= fy / k = 1e-3: ...`` bounds the printed number by the last number before the
    colon; ``# ~[1.0, 0.1]`` or ``# 1.0, 0.1`` gives the printed numbers.
    """
    prints = [line for line in snippet.splitlines() if line.startswith("print(") and "#" in line]
    if not prints:
        return None
    comment = prints[-1].split("#", 1)[1].strip()
    if comment.startswith("<="):
        return "<=", float(re.findall(NUMBER, comment.split(":")[0])[-1])
    return "~", [float(x) for x in re.findall(NUMBER, comment)]


def run_snippet(workdir, index):
    completed = subprocess.run([sys.executable, "-c", SNIPPETS[index]], cwd=workdir, capture_output=True,
                               text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr[-3000:]
    return completed.stdout


@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_readme_python_snippet_runs(workdir, index):
    run_snippet(workdir, index)


PROMISING = [index for index, snippet in enumerate(SNIPPETS) if promise(snippet) is not None]


def test_most_snippets_promise_a_value():
    assert len(PROMISING) >= 4


@pytest.mark.parametrize("index", PROMISING)
def test_a_snippet_prints_what_its_comment_promises(workdir, index):
    kind, expected = promise(SNIPPETS[index])
    # the last line of nothing but numbers: hosts such as libcosim log to stdout too
    line = [text for text in run_snippet(workdir, index).splitlines() if re.fullmatch(r"[\[\]\d\s,.eE+-]+", text)][-1]
    printed = [float(x) for x in re.findall(NUMBER, line)]
    if kind == "<=":
        assert len(printed) == 1 and printed[0] <= expected, printed
    else:
        assert printed == pytest.approx(expected, rel=1e-6, abs=1e-6), printed


def snippet_with(text: str) -> int:
    """The index of the one snippet that contains ``text``."""
    found = [index for index, snippet in enumerate(SNIPPETS) if text in snippet]
    assert len(found) == 1, f"{len(found)} snippets contain {text!r}"
    return found[0]


LIBCOSIM_SNIPPETS = [index for index, snippet in enumerate(SNIPPETS) if "libcosimpy" in snippet]


@pytest.mark.parametrize("index", LIBCOSIM_SNIPPETS)
def test_a_libcosim_snippet_prints_only_its_result(workdir, index):
    """libcosim logs its set-up at debug level (67 lines before the result) unless the snippet lowers it."""
    assert len(run_snippet(workdir, index).splitlines()) == 1


def test_the_fmpy_recipe_reports_the_refused_step_and_its_reason(workdir):
    printed = run_snippet(workdir, snippet_with("logStatusDiscard")).splitlines()
    assert printed[0].startswith("the run stopped at t = 0.5 s of 1 s: ParticleOnLine instance")
    assert "`fy` must be finite, got nan" in printed[0]
    assert printed[1:] == ["0.5"]


def test_the_solve_path_code_snippet_decodes_fmpys_column(workdir):
    printed = run_snippet(workdir, snippet_with("solver_path_of_code")).splitlines()
    assert printed == ["['compiled_cg_definite_jacobian', 'none']"]

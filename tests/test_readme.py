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


@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_readme_python_snippet_runs(workdir, index):
    completed = subprocess.run([sys.executable, "-c", SNIPPETS[index]], cwd=workdir, capture_output=True,
                               text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr[-3000:]

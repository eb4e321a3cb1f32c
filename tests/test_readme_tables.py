"""Each FMU's variables, declared once in its slave class: the built model description states
exactly the declarations, and the docs' variable tables are the declarations' rendering (and the
table of solve path codes is SOLVE_PATH_CODES's).

Run ``python -m tests.test_readme_tables`` to rewrite the docs' tables after changing a declaration.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from fmpy import read_model_description

from fmu_src.crane_tip import CraneTip
from fmu_src.declarations import declared_variables, variable_table
from fmu_src.drag_controller import DragController
from fmu_src.mass_spring import SOLVE_PATH_CODES, MassSpring
from fmu_src.particle_on_line import ParticleOnLine
from fmu_src.scene_fmu import scene_slave
from tests.conftest import TETHER_SCENE

ROOT = Path(__file__).resolve().parents[1]
HEADER = "| name | causality / variability | meaning |"
#: The page holding each FMU's variable table.
#: (the exported tether is the example of docs/ports.md; the build exports it with the other FMUs)
TETHER = scene_slave("Tether", TETHER_SCENE)
TABLE_PAGES = {ParticleOnLine: "docs/fmus.md", DragController: "docs/pipelines.md", MassSpring: "docs/scenes.md",
               TETHER: "docs/ports.md", CraneTip: "docs/ports.md"}
SLAVES = tuple(TABLE_PAGES)
#: A page with two tables marks each with a comment line before it.
MARKED = {TETHER, CraneTip}


def marker(slave) -> str | None:
    return f"<!-- variables of {slave.__name__} -->" if slave in MARKED else None


#: The table of ``solver_path_code`` values, on MassSpring's page.
CODE_HEADER = "| `solver_path_code` | `solver_path` |"
CODE_PAGE = "docs/scenes.md"


def code_table() -> str:
    """The docs' table of solve path codes (each path's code; the definite Jacobian's 100 is in the text)."""
    rows = [CODE_HEADER, "| --- | --- |"]
    rows += [f"| {code} | `{path}` |" for path, code in sorted(SOLVE_PATH_CODES.items(), key=lambda item: item[1])]
    return "\n".join(rows)


def page_table(path: Path, header: str = HEADER, mark: str | None = None) -> tuple[list[str], int, int]:
    """The page's lines and the start and end line of its one table that begins with ``header`` (the first
    after the line ``mark``, where given)."""
    lines = path.read_text().splitlines()
    if mark is not None:
        assert lines.count(mark) == 1, f"{path} should hold the line {mark} once"
        after = lines.index(mark)
        starts = [index for index, line in enumerate(lines) if index > after and line.strip() == header][:1]
    else:
        starts = [index for index, line in enumerate(lines) if line.strip() == header]
    assert len(starts) == 1, f"{path} should hold exactly one table headed {header}"
    end = starts[0]
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return lines, starts[0], end


def rewrite_tables() -> None:
    tables = [(ROOT / page, HEADER, variable_table(slave), marker(slave)) for slave, page in TABLE_PAGES.items()]
    for path, header, table, mark in [*tables, (ROOT / CODE_PAGE, CODE_HEADER, code_table(), None)]:
        lines, start, end = page_table(path, header, mark)
        lines[start:end] = table.splitlines()
        path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("slave", SLAVES, ids=lambda slave: slave.__name__)
def test_the_docs_table_is_the_rendering_of_the_declarations(slave):
    lines, start, end = page_table(ROOT / TABLE_PAGES[slave], HEADER, marker(slave))
    assert "\n".join(lines[start:end]) == variable_table(slave), (
        f"{TABLE_PAGES[slave]} differs from {slave.__name__}'s declarations; run `python -m tests.test_readme_tables`")


def test_the_docs_table_of_solve_path_codes_is_the_rendering_of_the_codes():
    lines, start, end = page_table(ROOT / CODE_PAGE, CODE_HEADER)
    assert "\n".join(lines[start:end]) == code_table(), (
        f"{CODE_PAGE}'s solve path codes differ from SOLVE_PATH_CODES; run `python -m tests.test_readme_tables`")


@pytest.mark.parametrize("slave", SLAVES, ids=lambda slave: slave.__name__)
def test_the_model_description_states_exactly_the_declarations(fmu_dir, slave):
    described = read_model_description(str(fmu_dir / f"{slave.__name__}.fmu")).modelVariables
    found = [(v.name, v.causality, v.variability, v.type, v.unit, v.description) for v in described]
    declared = [(d.name, d.causality.name, d.variability.name, d.fmi_type, d.unit, d.description)
                for d in declared_variables(slave)]
    assert found == declared


@pytest.mark.parametrize("slave", SLAVES, ids=lambda slave: slave.__name__)
def test_every_start_value_is_the_declared_default(fmu_dir, slave):
    described = {v.name: v for v in read_model_description(str(fmu_dir / f"{slave.__name__}.fmu")).modelVariables}
    for declaration in declared_variables(slave):
        if declaration.causality.name == "output":
            continue  # calculated: no start value
        start = described[declaration.name].start
        if declaration.fmi_type == "String":
            assert start == declaration.default, declaration.name
        else:
            assert float(start) == declaration.default, declaration.name


if __name__ == "__main__":
    rewrite_tables()
    sys.exit(0)

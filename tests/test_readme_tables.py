"""Each FMU's variables, declared once in its slave class: the built model description states
exactly the declarations, and the docs' variable tables are the declarations' rendering.

Run ``python -m tests.test_readme_tables`` to rewrite the docs' tables after changing a declaration.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from fmpy import read_model_description

from fmu_src.declarations import declared_variables, variable_table
from fmu_src.drag_controller import DragController
from fmu_src.mass_spring import MassSpring
from fmu_src.particle_on_line import ParticleOnLine

ROOT = Path(__file__).resolve().parents[1]
HEADER = "| name | causality / variability | meaning |"
#: The page holding each FMU's variable table.
TABLE_PAGES = {ParticleOnLine: "docs/fmus.md", DragController: "docs/pipelines.md", MassSpring: "docs/scenes.md"}
SLAVES = tuple(TABLE_PAGES)


def page_table(path: Path) -> tuple[list[str], int, int]:
    """The page's lines and the start and end line of its one variable table."""
    lines = path.read_text().splitlines()
    starts = [index for index, line in enumerate(lines) if line.strip() == HEADER]
    assert len(starts) == 1, f"{path} should hold exactly one variable table"
    end = starts[0]
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return lines, starts[0], end


def rewrite_tables() -> None:
    for slave, page in TABLE_PAGES.items():
        lines, start, end = page_table(ROOT / page)
        lines[start:end] = variable_table(slave).splitlines()
        (ROOT / page).write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("slave", SLAVES, ids=lambda slave: slave.__name__)
def test_the_docs_table_is_the_rendering_of_the_declarations(slave):
    lines, start, end = page_table(ROOT / TABLE_PAGES[slave])
    assert "\n".join(lines[start:end]) == variable_table(slave), (
        f"{TABLE_PAGES[slave]} differs from {slave.__name__}'s declarations; run `python -m tests.test_readme_tables`")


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

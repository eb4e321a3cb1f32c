"""The docs' variable tables against the built model descriptions: names, causality, variability,
type, and the default where a row states one for one variable."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from fmpy import read_model_description

ROOT = Path(__file__).resolve().parents[1]
HEADER = "| name | causality / variability | meaning |"
#: The page holding each FMU's variable table.
TABLE_PAGES = {"ParticleOnLine": "docs/fmus.md", "DragController": "docs/pipelines.md", "MassSpring": "docs/scenes.md"}
TABLE_FMUS = tuple(TABLE_PAGES)
CAUSALITIES = {"parameter": "parameter", "parameters": "parameter", "input": "input", "inputs": "input",
               "output": "output", "outputs": "output"}
TYPES = ("String", "Integer", "Boolean")


def readme_tables() -> list[dict[str, dict]]:
    """Each table, in TABLE_FMUS order: name -> {causality, variability (or None), type, default (or None)}."""
    tables = []
    for page in TABLE_PAGES.values():
        found = page_tables(ROOT / page)
        assert len(found) == 1, f"{page} should hold exactly one variable table"
        tables += found
    return tables


def page_tables(path: Path) -> list[dict[str, dict]]:
    tables, lines = [], path.read_text().splitlines()
    for start, line in enumerate(lines):
        if line.strip() != HEADER:
            continue
        table = {}
        for row in lines[start + 2:]:
            if not row.startswith("|"):
                break
            names_cell, kind_cell, meaning = (cell.strip() for cell in row.strip("|").split("|", 2))
            names = re.findall(r"`([^`]+)`", names_cell)
            words = kind_cell.replace(",", " ").split()
            causality = next(CAUSALITIES[w] for w in words if w in CAUSALITIES)
            variability = next((w for w in words if w in ("tunable", "fixed")), None)
            fmi_type = next((w for w in words if w in TYPES), "Real")
            default = re.search(r"default (-?[0-9.e+-]+)", meaning)
            for name in names:
                table[name] = {"causality": causality, "variability": variability, "type": fmi_type,
                               "default": float(default.group(1).rstrip(".")) if default and len(names) == 1 else None}
        tables.append(table)
    return tables


def test_the_readme_has_one_table_per_fmu():
    assert len(readme_tables()) == len(TABLE_FMUS)


@pytest.mark.parametrize("index, name", list(enumerate(TABLE_FMUS)))
def test_a_readme_table_lists_exactly_the_fmus_variables(fmu_dir, index, name):
    variables = {v.name for v in read_model_description(str(fmu_dir / f"{name}.fmu")).modelVariables}
    assert set(readme_tables()[index]) == variables


@pytest.mark.parametrize("index, name", list(enumerate(TABLE_FMUS)))
def test_a_readme_table_states_each_variables_causality_variability_type_and_default(fmu_dir, index, name):
    variables = {v.name: v for v in read_model_description(str(fmu_dir / f"{name}.fmu")).modelVariables}
    for variable_name, documented in readme_tables()[index].items():
        variable = variables[variable_name]
        assert documented["causality"] == variable.causality, variable_name
        assert documented["type"] == variable.type, variable_name
        if documented["variability"] is not None:
            assert documented["variability"] == variable.variability, variable_name
        if documented["default"] is not None:
            assert documented["default"] == pytest.approx(float(variable.start)), variable_name

"""`stiffspring build` / `python build_fmu.py`: the option the README names, in plain-text help."""

from __future__ import annotations

import pytest

import stiffspring.build as build_module
from stiffspring import cli


def help_text(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 0
    return capsys.readouterr().out


def test_the_help_names_the_out_option_of_the_readme(capsys):
    text = help_text(capsys, ["build", "--help"])
    assert "--out DIR" in text and "--dest" not in text


def test_the_help_is_plain_text(capsys):
    assert "``" not in help_text(capsys, ["build", "--help"])


@pytest.fixture
def built(monkeypatch):
    """The folders the FMUs would be built into (nothing is built)."""
    folders = []
    monkeypatch.setattr(build_module, "build", lambda name, dest: folders.append(dest) or dest / f"{name}.fmu")
    return folders


@pytest.mark.parametrize("option", ["--out", "--dest"])
def test_out_and_its_older_name_dest_choose_the_folder(tmp_path, built, option):
    assert build_module.main([option, str(tmp_path / "fmus"), "MassSpring"]) == 0
    assert built == [tmp_path / "fmus"] and (tmp_path / "fmus").is_dir()

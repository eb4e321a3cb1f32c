# The README's two commands: `make demo` (the main job) and `make test` (the tests).
# Each creates .venv when it is missing and installs what it needs into it; an
# install is redone only when pyproject.toml changed since (the stamp files).

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test fmus

# ParticleOnLine through fmpy, implicit vs explicit Euler at h k = 2.5: prints the
# comparison and writes out/explicit_vs_implicit.png.
demo: fmus
	$(BIN)/python examples/explicit_vs_implicit.py

# dist/: the three FMUs and the SSP.
fmus: $(VENV)/.installed-demo
	$(BIN)/python build_fmu.py

# The tests build their own FMUs, into a temporary folder.
test: $(VENV)/.installed-test
	$(BIN)/python -m pytest

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed-demo: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -e '.[plot,cosim,cluster]'
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -e '.[test]'
	touch $@

# Two commands on a fresh machine (Python >= 3.10, make):
#   make demo   sets everything up in .venv and runs the main job (flowkit demo)
#   make test   sets everything up in .venv and runs the test suite (what CI runs)
# The set-up runs once; it runs again when pyproject.toml changes.
PYTHON ?= python3
VENV ?= .venv
# Where pip finds CPU torch: empty for an index that serves the CPU build (as on the project's
# machines); elsewhere make TORCH_INDEX="--index-url https://download.pytorch.org/whl/cpu".
TORCH_INDEX ?=
BIN := $(VENV)/bin

.PHONY: demo test

demo: $(VENV)/.installed
	$(BIN)/flowkit demo

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q

# CPU torch goes in first: a loose torch requirement could otherwise pull a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip "setuptools>=77"
	$(BIN)/python -m pip install --quiet $(TORCH_INDEX) torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[all]"
	touch $@

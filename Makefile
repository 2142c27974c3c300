# Two commands on a fresh machine (Python >= 3.10, make):
#   make demo   sets everything up in .venv and runs the main job (flowkit demo)
#   make test   sets everything up in .venv and runs the test suite (what CI runs), then test-runtime
#   make test-runtime   the runtime as users install it: `pip install .` (no extras, no torch) in a
#               second venv, .venv-runtime, and the tests marked `runtime` against that installed copy
# The set-up runs once; it runs again when pyproject.toml changes.
PYTHON ?= python3
VENV ?= .venv
# Where pip finds CPU torch: empty for an index that serves the CPU build (as on the project's
# machines); elsewhere make TORCH_INDEX="--index-url https://download.pytorch.org/whl/cpu".
TORCH_INDEX ?=
BIN := $(VENV)/bin
RUNTIME_VENV ?= .venv-runtime
RUNTIME_BIN := $(abspath $(RUNTIME_VENV))/bin
# What goes into the wheel: a plain `pip install .` copies it, so flowkit is reinstalled there when
# any of it changes (else test-runtime would test a stale copy); the folders, for added or deleted files.
WHEEL_INPUTS := pyproject.toml README.md $(shell find flowkit -name __pycache__ -prune -o \( -type d -o -name '*.py' \) -print) \
	$(wildcard models/zeroflow.onnx models/zeroflow.encoder.onnx models/zeroflow.decoder.onnx models/zeroflow.md)

.PHONY: demo test test-runtime

demo: $(VENV)/.installed
	$(BIN)/flowkit demo

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q
	$(MAKE) --no-print-directory test-runtime

# From tests/, so that `import flowkit` finds the installed copy and not the checkout's flowkit/
# (tests/test_runtime_install.py checks that, and that torch is absent, when FLOWKIT_RUNTIME_ONLY=1).
test-runtime: $(RUNTIME_VENV)/.installed
	cd tests && env -u PYTHONPATH FLOWKIT_RUNTIME_ONLY=1 \
		FLOWKIT_REAL_DATA="$${FLOWKIT_REAL_DATA:-$(CURDIR)/../shared/data/real}" \
		$(RUNTIME_BIN)/python -m pytest -q -m runtime -p no:cacheprovider .

# CPU torch goes in first: a loose torch requirement could otherwise pull a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip "setuptools>=77"
	$(BIN)/python -m pip install --quiet $(TORCH_INDEX) torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[all]"
	touch $@

# No torch and no extras: only the core dependencies pyproject.toml lists, plus pytest. The venv is
# made afresh when pyproject.toml changes; flowkit itself is reinstalled when its files change.
$(RUNTIME_VENV)/.created: pyproject.toml
	$(PYTHON) -m venv --clear $(RUNTIME_VENV)
	$(RUNTIME_BIN)/python -m pip install --quiet --upgrade pip
	$(RUNTIME_BIN)/python -m pip install --quiet "pytest>=7,<10"
	touch $@

# setuptools builds in build/ of the checkout and reuses build/lib: a module deleted from flowkit/
# would stay in the wheel, so that folder goes first.
$(RUNTIME_VENV)/.installed: $(RUNTIME_VENV)/.created $(WHEEL_INPUTS)
	rm -rf build/lib
	$(RUNTIME_BIN)/python -m pip install --quiet .
	touch $@

# The two commands of the README. Each creates .venv if missing and installs the project first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

# The suite's plan on the paper's field twin: the head calibrated on a surveyed pillar, then the
# 1000-sample four-position session solved with that calibration (docs/field.md).
demo: $(STAMP)
	$(VENV)/bin/hil field calibrate --out out/demo-calibration --overwrite
	$(VENV)/bin/hil field run --mock --calibration out/demo-calibration/calibrated.toml --out out/demo --overwrite

# The import contracts of pyproject.toml (layers, no circles) first, then every test on every core
# (pytest-xdist); tests sharing an expensive fixture stay on one worker (tests/conftest.py).
test: $(STAMP)
	$(VENV)/bin/lint-imports
	$(VENV)/bin/pytest -q -p no:cacheprovider -n auto --dist loadgroup --durations=15

bench: $(STAMP)
	$(PY) -m pip install --quiet -e ".[bench]"
	$(PY) benchmarks/run_all.py

clean:
	rm -rf out .pytest_cache .import_linter_cache

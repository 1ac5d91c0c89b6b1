# The two commands of the README's quick start: `make demo` and `make test`.
# Each creates .venv (and installs the project into it) when it is missing or stale.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export TORQUEMATCH_DATA ?= $(abspath ../shared/data)

.PHONY: demo test lint

$(VENV)/.installed: pyproject.toml setup.py protocol/_posecodec.c
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/torquematch demo

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q

lint: $(VENV)/.installed
	$(BIN)/ruff check protocol nodes tools tests
	$(BIN)/mypy protocol

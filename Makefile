# hexapose developer entry points.  `make test` and `make demo` create .venv
# when missing and install the project into it (a real, non-editable install,
# so the tests see exactly what `pip install .` ships).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
SOURCES := pyproject.toml $(shell find solvers daemon replay dbc -type f \( -name '*.py' -o -name '*.toml' -o -name '*.dbc' -o -name '*.json' \) 2>/dev/null)

.PHONY: test test-host test-vcan demo install-dev bench clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(VENV)/.installed: $(VENV)/bin/python $(SOURCES)
	$(PY) -m pip install -q '.[test]'
	@touch $@

## test: every test: host tests, then the vcan tests (host vcan0, else inside User-Mode Linux)
test: $(VENV)/.installed
	$(PY) -m pytest -q -m "not vcan and not uml_systemd" tests
	$(PY) tests/harness/run_vcan.py

test-host: $(VENV)/.installed
	$(PY) -m pytest -q -m "not vcan and not uml_systemd" tests

## demo: solve the shipped example measurements with every method and print the table
demo: $(VENV)/.installed
	$(VENV)/bin/hexapose demo

bench: $(VENV)/.installed
	$(VENV)/bin/hexapose bench all

## install-dev: editable install for working on the code
install-dev: $(VENV)/bin/python
	$(PY) -m pip install -q -e '.[test]'

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

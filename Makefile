# softtwin: `make run` starts the demo, `make test` runs every test (Python, firmware, web).
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test setup test-python test-firmware firmware-avr test-web web clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

run: setup
	$(VENV)/bin/softtwin observe --robot robots/peter.toml --tare-s 1.5 examples/peter-sensors.csv

test: setup test-python test-firmware test-web

test-python: setup
	$(VENV)/bin/pytest

test-firmware:
	@if [ -f firmware/CMakeLists.txt ]; then $(MAKE) -C firmware test avr; fi

test-web:
	@if [ -f web/package.json ]; then $(MAKE) -C web test; fi

clean:
	rm -rf $(VENV) build firmware/build web/node_modules web/dist

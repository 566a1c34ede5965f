# softtwin: `make run` starts the demo, `make test` runs every test (Python, firmware, web).
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Debian packages: tools/system-deps.sh installs the missing ones (apt-get, through sudo when
# not root) and is a no-op when all are there. `make run` (and setup, web) checks what running
# needs, any test-* goal everything; `make ... SYSTEM_DEPS=` skips the check.
SYSTEM_DEPS ?= tools/system-deps.sh
DEPS_SET := $(if $(filter test test-%,$(MAKECMDGOALS)),test,run)

.PHONY: run test setup system-deps lint test-python test-firmware test-web web clean

setup: system-deps $(STAMP)

system-deps:
	@$(if $(SYSTEM_DEPS),$(SYSTEM_DEPS) $(DEPS_SET),:)

$(STAMP): pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,foxglove,ros2]'
	$(PY) -m softtwin.ros2.msgbuild
	touch $@

# the server on the built-in digital twin; it prints the URL to open (with its token)
run: setup web
	$(VENV)/bin/softtwin serve --sim --host 127.0.0.1 --port 8080

# the headset app, built by vite into src/softtwin/web_dist/ (only when its sources changed)
web:
	$(MAKE) -C web build

test: setup lint test-python test-firmware test-web

# ruff (lint and format) and mypy keep the Python honest
lint: setup
	$(VENV)/bin/ruff check src tests benchmarks protocol
	$(VENV)/bin/ruff format --check src tests benchmarks protocol
	$(VENV)/bin/mypy

test-python: setup
	$(VENV)/bin/pytest

test-firmware: system-deps
	$(MAKE) -C firmware test avr

test-web: setup
	E2E_SERVER=real $(MAKE) -C web test

clean:
	rm -rf $(VENV) build firmware/build firmware/build-avr firmware/build-sim web/node_modules src/softtwin/web_dist web/test-artifacts

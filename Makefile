# The two commands of the README: `make up` (train) and `make test` (lint + tests).
# `make compose-test`: the deploy/ compose stack for real on Podman (deploy/compose-test.sh; root, a few minutes).
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: up test compose-test

$(VENV)/bin/activate:
	python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch 2.13.0 first: it is the CPU build on this disk; a plain torch requirement pulls a CUDA build.
	$(PIP) install -q torch==2.13.0

$(VENV)/.installed-test: $(VENV)/bin/activate pyproject.toml
	$(PIP) install -q -e '.[test]'
	$(PY) -m common.gym_plugin
	touch $@

# The recipe that learns from pixels through the service (asymmetric actor-critic), on a 2-core machine.
up: $(VENV)/.installed-test
	$(VENV)/bin/mac up --preset pixels --actors 2 --max-steps 100000

test: $(VENV)/.installed-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q --durations=15

compose-test: $(VENV)/.installed-test
	VENV=$(VENV) deploy/compose-test.sh

# One-command entry points (see README):
#   make demo   install into .venv and run the embedded end-to-end demo on this machine
#   make test   install into .venv (with test extras) and run the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: demo test install install-test clean-venv

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

install: $(VENV)/bin/python
	$(PIP) install --quiet -e ".[sim,rlds]"

# torch is pinned to the CPU wheel first: a bare range would pull a multi-GB CUDA build.
install-test: $(VENV)/bin/python
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e ".[test]"

demo: install
	$(PY) train.py --config configs/demo.py --workdir runs/demo

test: install-test
	$(PY) -m pytest

clean-venv:
	rm -rf $(VENV)

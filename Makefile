# One-command entry points (see README):
#   make demo   install into .venv and run the embedded end-to-end demo on this machine
#   make test   install into .venv (with test extras) and run the test suite
#   make lint   ruff check + ruff format --check (CI runs it before the tests)
# Both install the locked versions (requirements/cpu-py3XX.txt, used as pip constraints); refresh the
# lock with `bash requirements/lock.sh` after changing a range in pyproject.toml.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
PYVER := $(shell $(PYTHON) -c 'import sys; print(f"{sys.version_info[0]}{sys.version_info[1]}")')
LOCK ?= requirements/cpu-py$(PYVER).txt

.PHONY: demo test lint install install-test check-lock clean-venv

check-lock:
	@test -f "$(LOCK)" || { echo "make: no lock file $(LOCK) for Python $(PYVER); locks exist for:" \
	  $$(ls requirements/cpu-py*.txt | sed 's/.*cpu-py\(.*\)\.txt/\1/'); \
	  echo "  use one of those Pythons (PYTHON=python3.11) or pass LOCK=<file>"; exit 1; }

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# setuptools' editable build warns, in a boxed banner, that a folder named like the package in the
# working directory may shadow it -- that folder is the package this editable install points at.
EDITABLE_QUIET := PYTHONWARNINGS="ignore:Editable installation:UserWarning"
install: check-lock $(VENV)/bin/python
	$(EDITABLE_QUIET) $(PIP) install --quiet -c $(LOCK) -e ".[sim,rlds]"

# The lock pins torch to the CPU test version: a bare range would pull a multi-GB CUDA build.
# openpi-client (the reference client the server tests drive) caps numpy below 2 although its wire
# code (msgpack + numpy buffers) runs on numpy 2; installed without its dependency pins, its own
# dependencies (websockets, msgpack, dm-tree, pillow) come locked with the test extras.
OPENPI_CLIENT := openpi-client==0.1.2
install-test: check-lock $(VENV)/bin/python
	$(EDITABLE_QUIET) $(PIP) install --quiet -c $(LOCK) -e ".[test]"
	$(PIP) install --quiet --no-deps "$(OPENPI_CLIENT)"

demo: install
	$(PY) train.py --config configs/demo.py --workdir runs/demo

lint: install-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# Test files run in parallel, one file per worker at a time (`--dist loadfile`: a file's module-scoped
# compiled fixtures are built once); one worker per core, at most TEST_WORKERS.
TEST_WORKERS ?= 4
test: install-test
	$(PY) -m pytest -n auto --maxprocesses $(TEST_WORKERS) --dist loadfile

clean-venv:
	rm -rf $(VENV)

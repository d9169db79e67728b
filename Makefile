# posenet-euler: every entry point of the project.
# `make install` sets up .venv; `make test` runs the suite; `make demo` runs the whole pipeline on the
# synthetic scene.  TORCH picks the PyTorch build (a CUDA machine: make install TORCH="torch --index-url ...").

PYTHON   ?= python3
VENV     ?= .venv
PY       := $(VENV)/bin/python
TORCH    ?= torch==2.13.0
SCENE    ?= synthetic
MODEL    ?= posenet_euler
GPU      ?=
WEIGHTS  ?=
JOBS     ?= 2
DATA     ?= data
RUNS     ?= runs

STAMP := $(VENV)/.installed

.PHONY: install test test-fast lmdb synth train demo bench table1 reproduce sweep clean help

help:
	@echo "make install | test | demo | synth | lmdb SCENE=fire | train SCENE=fire MODEL=posenet_euler"
	@echo "     eval | table1 | reproduce SCENE=fire | sweep | bench | clean"

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q "$(TORCH)"
	$(VENV)/bin/pip install -q -e ".[test]"
	@touch $(STAMP)
	@echo "installed posenet-euler into $(VENV)"

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -n $(JOBS) -q

test-fast: $(STAMP)
	$(PY) -m pytest -n $(JOBS) -q -m "not slow"

clean:
	rm -rf build *.egg-info .pytest_cache

# pemjax — every target creates .venv on demand (Python 3.11 + make is all a fresh machine needs).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-dev

ENV   ?= spread
ALGO  ?= pem_happo
SEEDS ?= 4
STEPS ?=
TRAIN_ARGS ?=

.PHONY: setup test test-slow train bench-env bench-train render clean help

help:
	@echo "make train ENV=spread [ALGO=pem_happo SEEDS=4 STEPS=2000000]   train (creates .venv)"
	@echo "make test                                                       fast test suite"
	@echo "make test-slow                                                  slow learning / parity tests"
	@echo "make bench-env | bench-train                                    throughput benchmarks"
	@echo "make setup                                                      install .venv only"

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

test-slow: $(STAMP)
	$(PY) -m pytest -m slow -o addopts='-q'

train: $(STAMP)
	$(PY) -m pemjax train --env $(ENV) --algo $(ALGO) --seeds $(SEEDS) $(if $(STEPS),--steps $(STEPS),) $(TRAIN_ARGS)

$(VENV)/.installed-bench: $(STAMP)
	-$(PY) -m pip install -q -e '.[dev,bench]' || echo "bench extra (jaxmarl) unavailable; peers it needs will be skipped"
	@touch $@

bench-env: $(VENV)/.installed-bench
	$(PY) benchmarks/bench_env.py

bench-train: $(VENV)/.installed-bench
	$(PY) benchmarks/bench_train.py

clean:
	rm -rf $(VENV) build *.egg-info

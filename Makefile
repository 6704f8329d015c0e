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

.PHONY: setup test test-slow train resume bench-env bench-train render clean help

help:
	@echo "make train ENV=spread [ALGO=pem_happo SEEDS=4 STEPS=2000000]   train (creates .venv)"
	@echo "make test                                                       fast test suite"
	@echo "make test-slow                                                  slow learning / parity tests"
	@echo "make resume RUN=runs/<time>_<env>_<algo>                       continue a killed run"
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

resume: $(STAMP)
	@test -n "$(RUN)" || { echo "make resume: set RUN=runs/<time>_<env>_<algo> (a run directory to continue)"; exit 2; }
	$(PY) -m pemjax train --resume $(RUN) $(TRAIN_ARGS)

# JaxMARL (the peer in the benchmarks) lives in its own venv: it pins other gymnasium versions.
PEERS := .venv-peers
$(PEERS)/.installed:
	@test -x $(PEERS)/bin/python || $(PYTHON) -m venv $(PEERS)
	-$(PEERS)/bin/pip install -q jaxmarl || echo "jaxmarl could not be installed; its column will be skipped"
	@touch $@

PEER_ENV = PEMJAX_JAXMARL_PYTHON=$(abspath $(PEERS))/bin/python

bench-env: $(STAMP) $(PEERS)/.installed
	$(PEER_ENV) $(PY) benchmarks/bench_env.py $(BENCH_ARGS)

bench-train: $(STAMP) $(PEERS)/.installed
	$(PEER_ENV) $(PY) benchmarks/bench_train.py $(BENCH_ARGS)

clean:
	rm -rf $(VENV) $(PEERS) build *.egg-info

# slackrl — the two commands a new user types are `make demo` and `make test`; `make` alone lists every target.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: help install demo lint test test-long test-fast reproduce bench bench-gpu bench-precision bench-impedance clean-results
.DEFAULT_GOAL := help

help: ## list the targets with what each does (this list)
	@awk 'BEGIN {FS = ":[^#]*## "} /^[a-zA-Z_-]+:.*## / {printf "  make %-16s %s\n", $$1, $$2}' $(MAKEFILE_LIST)

install: $(STAMP) ## create .venv (if missing) and install slackrl with its dev extras (torch pinned by constraints.txt)

$(STAMP): pyproject.toml constraints.txt
	@# MuJoCo renders offscreen through EGL (`slackrl eval --render`): Debian's libegl1 + libegl-mesa0, added when
	@# missing, as root, where apt-get exists (elsewhere: install them, or OSMesa's libosmesa6 with MUJOCO_GL=osmesa).
	@# Best effort: without them (no apt, no package lists reachable) everything but rendering works.
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && ! ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so.0'; then \
		{ apt-get update -qq && apt-get install -y -qq --no-install-recommends libegl1 libegl-mesa0; } \
		|| echo "note: libegl1 libegl-mesa0 not installed: 'slackrl eval --render' of MuJoCo tasks needs them (or OSMesa)"; fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev,ray,video,tensorboard,parquet,discrete]"
	touch $(STAMP)

demo: install ## train, test and report the 'demo' experiment (minutes on 2 CPU cores)
	$(BIN)/slackrl train --experiment demo
	$(BIN)/slackrl eval --experiment demo --perturb
	$(BIN)/slackrl report --experiment demo

lint: install ## ruff (lint and import order) and mypy (strict on algo/, store/, files/ and the record types)
	$(BIN)/ruff check slackrl tests benchmarks
	$(BIN)/mypy

test: lint ## lint, then run the test suite (without the learning runs marked long: make test-long)
	$(BIN)/python -m pytest -q -m "not long"

test-long: install ## the learning runs of several minutes each: the paper preset learns Pendulum, and the learning tests again with compile = on
	$(BIN)/python -m pytest -q -m long

test-fast: install ## the suite without the tests marked slow (under 2 minutes on 2 cores)
	$(BIN)/python -m pytest -q -m "not slow"

REPRO_DB := results/paper-tiny.db
reproduce: install ## train, test and report 'paper-tiny' (about 90 min on 2 cores), then regenerate REPRODUCTION.md, docs/reproduction-*.png and the shipped data docs/reproduction/
	$(BIN)/slackrl train --experiment paper-tiny --db $(REPRO_DB)
	$(BIN)/slackrl eval --experiment paper-tiny --perturb --db $(REPRO_DB)
	$(BIN)/slackrl report --experiment paper-tiny --db $(REPRO_DB)
	$(BIN)/slackrl reproduce --db $(REPRO_DB) --experiment paper-tiny --out REPRODUCTION.md --docs docs

bench: install ## throughput benchmark against Stable-Baselines3, 3 rounds (about 60-70 min on 2 cores with the compiled and busy cases, twice that with --isa avx2; appends to BENCHMARKS.md); options in BENCH_ARGS, e.g. BENCH_ARGS="--isa avx2"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[bench]"
	$(BIN)/python benchmarks/throughput.py $(BENCH_ARGS)

bench-gpu: install ## on a CUDA machine (under 8 min): a 2-member Hopper train/eval/report on the GPU, then a 24-member update eager, compiled and with CUDA graphs (ms and kernel launches per update; appends to BENCHMARKS.md); options in BENCH_ARGS
	$(BIN)/python benchmarks/gpu.py $(BENCH_ARGS)

bench-precision: install ## bf16 against fp32 learning on the 'precision' experiment (~35 min on 2 cores; appends to BENCHMARKS.md)
	$(BIN)/python benchmarks/precision.py

bench-impedance: install ## the variable-impedance learning check: trains impedance-small (about 60 min of training and 20 of tests on 2 cores at task revision 2), Table I beside the paper's (appends to docs/impedance.md)
	$(BIN)/python benchmarks/impedance.py --experiment impedance-small --group-size 3

clean-results: ## delete everything under results/ (the database, policies, checkpoints, reports)
	find results -mindepth 1 ! -name .gitkeep -delete

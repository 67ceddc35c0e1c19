# Two commands do everything (see README):  make studio  |  make test-all  (make test: the fast tier)
# Both are idempotent: set-up steps skip what is already installed.

SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
APT_PACKAGES := build-essential python3-dev portaudio19-dev libfluidsynth3 chromium chromium-driver libegl1 libgl1-mesa-dri
SONG ?= clair_de_lune
OUT ?= runs/rollout-$(SONG)

.PHONY: setup system venv studio rollout test test-all bench

setup: system venv

system:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	@touch $@

studio: setup
	$(VENV)/bin/cantabile-studio --song $(SONG)

rollout: setup
	$(VENV)/bin/cantabile rollout --song $(SONG) --out $(OUT)

# One worker per core (pytest-xdist), each test file kept on one worker (module fixtures:
# one studio, one browser); the longest files are dispatched first (tests/conftest.py).
# Each worker computes on one thread (torch, BLAS), and so does each training run a test
# starts (`cantabile train` honours OMP_NUM_THREADS): one worker per core already fills the
# machine, and threads waiting on the core the other worker holds made a run's updates
# about three times slower. The audio metrics run on one BLAS thread in any case (RESULTS.md is
# checked exactly: `metrics.audio_metrics`).
PYTEST := $(PY) -m pytest -q -n auto --dist loadfile --no-loadscope-reorder
test test-all: export OMP_NUM_THREADS := 1

test: setup  # the fast tier, between changes: everything not marked slow or browser
	$(PYTEST) -m "not slow and not browser"

test-all: setup  # every tier (CI): the fast one, the browser, Ray, training processes, video
	$(PYTEST)

bench: setup
	$(PY) benchmarks/env_step.py

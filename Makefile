# Set-up, tests, lint and benchmarks. Every target installs what it needs first (see `install`).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test test-all lint type bench clean

# torch first, as its CPU build: pip's default index would pull a CUDA build (GBs) that these small networks do not
# use. Elsewhere pick another, e.g. `make install TORCH="torch --index-url https://download.pytorch.org/whl/cpu"`.
TORCH ?= torch==2.13.0

$(STAMP): pyproject.toml
	@echo "== creating $(VENV) (python3 -m venv)"
	python3 -m venv $(VENV)
	@echo "== upgrading pip"
	$(PY) -m pip install --quiet --upgrade pip
	@echo "== installing $(TORCH) (CPU build first; override with TORCH=...)"
	$(PY) -m pip install --quiet $(TORCH)
	@echo "== installing sb3-diskill (editable) with its test extra: stable-baselines3, sb3-contrib, rl-zoo3,"
	@echo "   gymnasium, mujoco, tensorboard, matplotlib, rliable, pytest, ruff, mypy, ray, mp-pytorch (a few minutes)"
	$(PY) -m pip install --quiet -e ".[tests]"
	touch $(STAMP)
	@echo "== installed: $$($(PY) -c 'import torch, stable_baselines3, mujoco; print("torch", torch.__version__, \
		"| stable-baselines3", stable_baselines3.__version__, "| mujoco", mujoco.__version__)')"

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m sb3_diskill.demo

test: $(STAMP)
	$(PY) -m pytest

test-all: $(STAMP)
	$(PY) -m pytest -m ""

lint: $(STAMP)
	$(VENV)/bin/ruff check sb3_diskill sb3_diskill_envs tests benchmarks

type: $(STAMP)
	$(PY) -m mypy

bench: $(STAMP)
	$(PY) benchmarks/episodes.py

clean:
	rm -rf $(VENV) build *.egg-info

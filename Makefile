# `make demo` and `make test` create .venv when it is missing and install what they need.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# torch is pinned to the CPU build kept on this machine's disk; a bare `torch` would pull CUDA.
TORCH  ?= torch==2.13.0

.PHONY: demo test test-slow test-all lint bench sysdeps clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[dev,ray]"
	@touch $(STAMP)

# Offscreen MuJoCo rendering needs OSMesa (or EGL); install it from Debian when missing.
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then \
		echo "installing libosmesa6 for offscreen rendering"; \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 libgl1 libegl1 >/dev/null) \
		|| echo "warning: could not install libosmesa6; rendering tests will be skipped"; \
	fi

demo: $(STAMP) sysdeps
	$(PY) -m rcnmp_opt.demo

test: $(STAMP) sysdeps
	MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa $(PY) -m pytest -q

test-slow: $(STAMP) sysdeps
	MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa $(PY) -m pytest -q -m slow

test-all: $(STAMP) sysdeps
	MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa $(PY) -m pytest -q -m ""

lint: $(STAMP)
	$(VENV)/bin/ruff check src envs baselines tests benchmarks examples
	$(VENV)/bin/ruff format --check src envs baselines tests benchmarks examples
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(PY) benchmarks/bench_optimizer.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# One entry point for users and CI. `make demo` and `make test` each set everything up.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
PACKAGES := v2x_msgs_py v2x_channel_sim v2x_estimator v2x_tracker v2x_bringup
STAMP := $(VENV)/.installed

# DDS stays on the loopback unless the user says otherwise; BLAS on one thread (docs/conventions.md, "Measured facts").
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: setup demo test lint colcon bench clean

setup: $(STAMP)

$(PY):
	python3 -m venv $(VENV)

$(STAMP): requirements.txt $(foreach p,$(PACKAGES),src/$(p)/setup.py) | $(PY)
	$(PIP) install --quiet --disable-pip-version-check -r requirements.txt
	$(PIP) install --quiet --disable-pip-version-check --no-deps --no-build-isolation $(foreach p,$(PACKAGES),-e src/$(p))
	touch $(STAMP)

DEMO_BAG ?= demo
DEMO_RATE ?= 5.0
KERNELS := $(PY) -c "from v2x_estimator.core import kernels; t = kernels.warm_up(); print(f'== estimator kernels (numba) ready: {t:.1f} s (compiled once per checkout, then loaded from the cache)' if kernels.AVAILABLE else '== numba not used: the estimator runs its numpy code')"

demo: $(STAMP)
	@$(KERNELS)
	@echo "== v2x-pipeline: the default lane pass (config/intersection.yaml), $(DEMO_RATE)x real time on simulated time"
	$(VENV)/bin/v2x-pipeline --params config/intersection.yaml --bag $(DEMO_BAG) --rate-factor $(DEMO_RATE) --force
	@echo "== the bag and its score: bags/$(DEMO_BAG)/ (score in bags/$(DEMO_BAG)/score/)"

lint: $(STAMP)
	$(VENV)/bin/ruff check src test bench
	$(VENV)/bin/mypy

colcon: $(STAMP)
	rm -rf build install log
	source $(VENV)/bin/activate && colcon --log-base log build --base-paths src --build-base build --install-base install

# The numeric reference tests (marker numeric_reference: they compare with recorded numbers)
# run a second time under another OpenBLAS kernel (SSE3, no FMA): their tolerances must follow
# from the conditioning of what they compare, not from the machine that recorded them.
test: lint colcon
	@$(KERNELS)
	$(PY) -m pytest
	OPENBLAS_CORETYPE=Prescott $(PY) -m pytest -m numeric_reference -q
	@echo "== the estimator tests again with numba disabled (the numpy path that runs where numba is absent)"
	NUMBA_DISABLE_JIT=1 $(PY) -m pytest -q test/estimator

bench: $(STAMP)
	@for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf build install log .mypy_cache .ruff_cache .pytest_cache

# torchrl_riskworld: `make demo` runs the main job end to end, `make test` runs the test suite.
# Both create the virtual environment on first use.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# CPU build of torch, pinned here (not in pyproject.toml) so that pip does not pull a CUDA build.
TORCH_PIN ?= torch==2.13.0
# The formatter's version, pinned: `make lint` checks its layout, which changes between ruff releases.
RUFF_PIN ?= ruff==0.17.7

.PHONY: venv test lint demo bench clean

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "$(TORCH_PIN)"
	$(PY) -m pip install --quiet -e ".[dev,vision,analysis,examples]" "$(RUFF_PIN)"
	touch $@

# Test processes (pytest-xdist): two halve the suite's time on CI's 2 cores; 0 runs it in this process.
TEST_WORKERS ?= 2

# The formatter owns the layout and the linter's rules hold (CI runs this target), then the suite, with its
# slowest tests listed.
test: venv lint
	$(PY) -m pytest -n $(TEST_WORKERS) --durations=15

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

demo: venv
	$(PY) -m torchrl_riskworld.experiments demo --out runs/demo

bench: venv
	$(PY) benchmarks/bench_model.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info

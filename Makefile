# torchrl_riskworld: `make demo` runs the main job end to end, `make test` runs the test suite.
# Both create the virtual environment on first use.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# CPU build of torch, pinned here (not in pyproject.toml) so that pip does not pull a CUDA build.
TORCH_PIN ?= torch==2.13.0

.PHONY: venv test lint demo bench clean

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "$(TORCH_PIN)"
	$(PY) -m pip install --quiet -e ".[dev,vision,analysis,examples]"
	touch $@

test: venv
	$(PY) -m pytest

lint: venv
	$(VENV)/bin/ruff check .

demo: venv
	$(PY) -m torchrl_riskworld.experiments demo --out runs/demo

bench: venv
	$(PY) benchmarks/bench_model.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info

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
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

test: venv
	$(PY) -m pytest

lint: venv
	$(VENV)/bin/ruff check .

demo: venv
	@echo "make demo: not yet available. It will generate a small RiskBench-like set on highway-env,"
	@echo "train the tiny preset, evaluate it against the baselines and print the table once the data"
	@echo "and training parts land. Until then, a forward and a loss on a synthetic batch:"
	$(PY) -c "import torch; from torchrl_riskworld import *; cfg = RiskWorldConfig.tiny(); \
	loss = RiskWorldLoss.from_config(make_riskworld(cfg), cfg); \
	out = loss(make_dummy_batch(cfg, 4, generator=torch.Generator().manual_seed(0))); \
	print({k: round(float(v), 4) for k, v in out.items()})"

bench: venv
	$(PY) benchmarks/bench_model.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info

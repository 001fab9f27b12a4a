# The two commands of the README: `make demo` (the main job on data_samples/) and `make test`.
# Each creates the virtual environment .venv/ and installs what it needs on first use.
PYTHON ?= python3
VENV ?= .venv
# The CPU wheel of torch; a bare `torch` requirement would pull a multi-GB CUDA build.
TORCH ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench-quick results checkpoints install data-samples clean

demo: $(STAMP)
	$(BIN)/cmmi-bench demo

test: $(STAMP)
	$(BIN)/python -m pytest

# Lint and formatting (ruff), the package's import contracts (pyproject.toml [tool.importlinter]) and
# mypy --strict on every layer of the package.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python tests/tools/installed_tree.py lint-imports
	$(BIN)/python tests/tools/installed_tree.py mypy

# The benchmark suite on small inputs (CI runs it after the tests): exits 1 when any case's
# outputs disagree with its anchor.
bench-quick: $(STAMP)
	$(BIN)/cmmi-bench bench --quick

# Measured learning (docs/results.md): cmmi, dfm and ego-mlp over 3 seeds on a curated synthetic world,
# POTR's run-time ablations on every cmmi checkpoint, all ten trained ablations at seed 0, scored on a
# curated world of another seed; its trainings took 394 min of wall time summed (one thread each;
# resumable).
# cmmi (4 + 28 epochs) and dfm (32) train for the same number of epochs.
# `cmmi-bench results` with its defaults is the complete plan (every trained ablation, 8 + 16 epochs of
# cmmi; hours of CPU). One thread: the numbers do not depend on the core count.
RESULTS_TRAINING = --train-scenes 20 --test-scenes 6 --cmmi-epochs 4 --cmmi-planning-epochs 28 --dfm-epochs 32 --ego-epochs 30
RESULTS_PLAN = $(RESULTS_TRAINING) --seeds 3 --ablation-seeds 1
results: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/cmmi-bench results --out runs/results --doc docs/results.md $(RESULTS_PLAN)

# The trained checkpoints data_samples/ ships (the demo scores them): seed 0 of cmmi, dfm and ego-mlp,
# trained exactly as `make results` trains its seed 0 (about 45 min of CPU, deterministic on CPU).
checkpoints: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/cmmi-bench results --out runs/checkpoints $(RESULTS_TRAINING) --seeds 1 \
		--ablation-seeds 0 --export-checkpoints data_samples/trained/checkpoints

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

# Regenerate the embedded synthetic dataset (byte-identical tables for the same options).
data-samples: $(STAMP)
	rm -rf data_samples/synthetic
	$(BIN)/cmmi-bench convert synthetic data_samples/synthetic --scenes 5 --seed 0 --duration 6 --event-share 0.8
	$(BIN)/cmmi-bench validate data_samples/synthetic
	rm -rf data_samples/trained/navtest-mini
	$(BIN)/cmmi-bench convert synthetic data_samples/trained/navtest-mini --scenes 2 --seed 2002 --image-size 64 \
		--val-fraction 1 --curate navsim
	$(BIN)/cmmi-bench validate data_samples/trained/navtest-mini

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# Set-up is part of every target: a bare machine with Python needs nothing else.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
CONFIG  ?= configs/cartpole.toml

.PHONY: run test lint bench falsify clean experiment report

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# Exactly this torch first: a CPU build lies on disk; any other pulls CUDA.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/shieldkit run --config $(CONFIG)

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 tests

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m bench.run_all

# >= 10^5 starts from the certified set of the main job's artifacts, on the frictionless plant and on
# the friction plant (the certified variant's friction; the effect the nominal model lacks); then a plant
# with 10x that friction, which the report must flag (transitions outside the GP band / the certified variant)
FALSIFY_OUT ?= runs/falsify
falsify: $(STAMP)
	$(BIN)/shieldkit falsify --artifact artifacts/cartpole/discrete --n-starts 100000 --horizon 500 \
		--out $(FALSIFY_OUT)/discrete.json
	$(BIN)/shieldkit falsify --artifact artifacts/cartpole/continuous --n-starts 100000 --horizon 500 \
		--out $(FALSIFY_OUT)/continuous.json
	$(BIN)/shieldkit falsify --artifact artifacts/cartpole/discrete --n-starts 100000 --horizon 500 \
		--plant friction --out $(FALSIFY_OUT)/discrete_friction.json
	$(BIN)/shieldkit falsify --artifact artifacts/cartpole/continuous --n-starts 100000 --horizon 500 \
		--plant friction --out $(FALSIFY_OUT)/continuous_friction.json
	$(BIN)/shieldkit falsify --artifact artifacts/cartpole/discrete --n-starts 10000 --horizon 500 \
		--plant friction --friction-cart 0.005 --friction-pole 0.00002 --out $(FALSIFY_OUT)/discrete_friction_10x.json

# The paper's experiment (all methods x seeds, ablations, reward sensitivity) and its report.
# PROFILE: tiny | quick (<= 15 min on 2 cores) | paper (<= 90 min) | full (the paper's budgets)
PROFILE ?= quick
experiment: $(STAMP)
	$(BIN)/shieldkit experiment --profile $(PROFILE) --out runs/experiment-$(PROFILE)

# Regenerates the committed reproduction report reports/cartpole/ (resumes finished runs)
REPORT_PROFILE ?= paper
report: $(STAMP)
	$(BIN)/shieldkit experiment --profile $(REPORT_PROFILE) --out runs/experiment-$(REPORT_PROFILE) \
		--report reports/cartpole

clean:
	rm -rf $(VENV) artifacts runs .pytest_cache

# Set-up on a fresh machine: `make demo` or `make test` (each creates .venv first).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= runs/demo

.PHONY: demo test test-slow lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# CPU build of PyTorch kept on this machine; must come before the package.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

.venv: $(VENV)/.installed

demo: .venv
	$(BIN)/dreamfill field calibrate --trials 20 --json $(OUT)/calibration.json --force

lint: .venv
	$(BIN)/ruff check dreamfill tests benchmarks

test: lint
	$(BIN)/python -m pytest -q

test-slow: .venv
	$(BIN)/python -m pytest -q -m slow

bench: .venv
	mkdir -p runs/bench
	$(BIN)/python benchmarks/field_speed.py --json runs/bench/field.json
	$(BIN)/python benchmarks/label_speed.py
	$(BIN)/python benchmarks/worldmodel_speed.py --json runs/bench/worldmodel.json
	$(BIN)/python benchmarks/dream_speed.py --compile --json runs/bench/dream.json
	$(BIN)/python benchmarks/field_predictability.py --json runs/bench/field_predictability.json
	$(BIN)/python benchmarks/tick_latency.py --json runs/bench/tick_latency.json

clean:
	rm -rf $(VENV) runs

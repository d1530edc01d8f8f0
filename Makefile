# Set-up on a fresh machine: `make demo` or `make test` (each creates .venv first).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= runs/demo

.PHONY: demo test test-slow lint bench clean
# `make bench QUICK=1`: every benchmark, shorter (a few minutes); the file says it was quick.
QUICK ?=

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# CPU build of PyTorch kept on this machine; must come before the package.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

.venv: $(VENV)/.installed

# The whole pipeline (issue 12): worksite → data → world model → agents → field and dream tests
# → $(OUT)/report.md, $(OUT)/results.json. A rerun skips the stages already done.
demo: .venv
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/dreamfill pipeline --preset quick --out $(OUT)

lint: .venv
	$(BIN)/ruff check dreamfill tests benchmarks

# One worker per core (pytest-xdist), each on one thread: most tests are single-threaded Python,
# and two torch processes at two threads each on two cores slow each other many times over.
# A test file stays on one worker, so its module fixtures are built once.
test: lint
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/python -m pytest -q -n auto --dist loadfile

test-slow: .venv
	$(BIN)/python -m pytest -q -m slow

# Every benchmark, one at a time, into runs/bench/*.json and BENCHMARKS.md (figure beside goal).
bench: .venv
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/python benchmarks/run_all.py \
		$(if $(QUICK),--quick) --dir runs/bench --pipeline $(OUT)/results.json --out BENCHMARKS.md

clean:
	rm -rf $(VENV) runs

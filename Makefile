# Two commands for a fresh machine: `make run` (dashboard on the simulated arm and orchard)
# and `make test` (the whole test suite). Both create .venv and install what they need.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench install snapshots clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	$(BIN)/orchard-servo urdf --print-path
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/orchard-servo serve --scenario outdoor-wind --data-dir data

test: $(STAMP)
	.ci/ensure-chromium
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/orchard-servo bench render --json --out benchmarks/results/render.json

snapshots: $(STAMP)
	$(BIN)/python benchmarks/snapshots.py --out docs/img

clean:
	rm -rf $(VENV) .cache

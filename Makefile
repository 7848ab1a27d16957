# Two entry points for a fresh clone:
#   make demo   set up, then run the main job on the simulated default
#   make test   set up, then lint and run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test bench

$(BIN)/stsi: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(BIN)/stsi

setup: $(BIN)/stsi

demo: setup
	$(BIN)/stsi model frf --table nbut --specimen nbut-sdof --plot out/nbut-sdof-bode.png --csv out/nbut-sdof-frf.csv
	$(BIN)/stsi model sweep --out out/sweeps

test: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest

bench: setup
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

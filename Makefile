# Two entry points for a fresh clone:
#   make demo   set up, then run the main job on the simulated default
#   make test   set up, then lint and run the test suite
#   make install-check   build the wheel, install it into a fresh venv, run it from elsewhere
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test bench install-check

$(BIN)/stsi: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(BIN)/stsi

setup: $(BIN)/stsi

# The main job: the simulated NBUT table with the 6.5 t / 7 Hz specimen over the virtual
# CAN bus, a random-excitation FRF run, the measured FRF against the model, indicators.
DEVICE := sim:nbut?specimen=nbut-sdof
demo: setup
	mkdir -p out
	rm -f out/nbut-random-frf.h5   # the demo's own previous run log: runs never overwrite
	$(BIN)/stsi run nbut-random-frf --device '$(DEVICE)' --yes --no-console --out out/nbut-random-frf.h5
	$(BIN)/stsi frf out/nbut-random-frf.h5 --plot out/nbut-frf-measured-vs-model.png --csv out/nbut-frf-measured.csv
	$(BIN)/stsi model frf --table nbut --specimen nbut-sdof --plot out/nbut-sdof-model-bode.png
	$(BIN)/stsi model sweep --out out/sweeps

test: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest

install-check: setup
	PY=$(BIN)/python .ci/install-check

bench: setup
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

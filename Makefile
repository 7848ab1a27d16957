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
	$(BIN)/stsi model sweep --out-dir out/sweeps
	@echo "make demo wrote:"
	@ls -1 out/nbut-random-frf.h5 out/nbut-frf-measured-vs-model.png out/nbut-frf-measured.csv \
		out/nbut-sdof-model-bode.png out/sweeps/* | sed 's/^/  /'
	@echo "call stsi as $(BIN)/stsi, or '. $(BIN)/activate' first to call it as stsi"

test: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest

install-check: setup
	PY=$(BIN)/python .ci/install-check

# Every benchmark (benchmarks/bench_*.py and validate_compensation.py), then one table of
# all their figures (target, measured min / median / max, same-run baseline, ratio).
#   make bench BENCH="bench_model bench_plant"   only these (file stems)
#   make bench QUICK=1                           seconds each: what CI runs
#   make bench ARGS="--part batch"               passed to each benchmark
# A benchmark that crashes is reported and the others still run; the exit status says so.
BENCH ?= $(sort $(basename $(notdir $(wildcard benchmarks/bench_*.py)))) validate_compensation \
	fault_matrix safe_stop_matrix calibration_matrix
BENCH_JSON ?= out/bench.jsonl
bench: setup
	@mkdir -p $(dir $(BENCH_JSON)); rm -f $(BENCH_JSON); failed=""; \
	for b in $(BENCH); do \
		echo "== $$b"; \
		STSI_BENCH_JSON=$(BENCH_JSON) MPLBACKEND=Agg $(BIN)/python benchmarks/$$b.py \
			$(if $(QUICK),--quick) $(ARGS) || failed="$$failed $$b"; \
	done; \
	echo; echo "== all benchmarks"; \
	if [ -s $(BENCH_JSON) ]; then $(BIN)/python benchmarks/_report.py collect $(BENCH_JSON); fi; \
	if [ -n "$$failed" ]; then echo "benchmarks that did not complete:$$failed"; exit 1; fi

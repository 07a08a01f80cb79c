# Two commands do all the set-up on a fresh machine (Python >= 3.10 with pip):
#   make demo   - create .venv, install forestslam, run the main job on the shipped sample -> reports/demo/
#   make test   - the same set-up, then the linter, the type checker and the whole test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.forestslam-installed
SAMPLE := sample_clouds/boreal_sample
PYTEST_WORKERS ?= 2
LINT_PATHS := forestslam tests bench scripts

.PHONY: setup demo lint test bench sample sample-sbet clean report-example

$(STAMP): pyproject.toml
	@bash scripts/check_system_deps.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/forestslam correct $(SAMPLE)/survey.laz --trajectory $(SAMPLE)/trajectory.csv --out reports/demo --overwrite \
		--reference $(SAMPLE)/reference_stems.csv --truth-trajectory $(SAMPLE)/truth_trajectory.csv

# The committed example report (reports/example/) is the demo's report.html and report.json.
report-example: demo
	mkdir -p reports/example && cp reports/demo/report.html reports/demo/report.json reports/example/

# Lint (ruff, the rules in pyproject.toml; formatting is not checked yet) and types (mypy, the package).
lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)
	$(BIN)/mypy forestslam

test: lint
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) -q

# Regenerate the committed sample (the commands its README records): the survey, then its SBET pair
# thinned to 50 Hz (the simulator's own 200 Hz SBET would be 2.9 MB).
sample: $(STAMP)
	$(BIN)/forestslam simulate $(SAMPLE) --scene sample --seed 7 --overwrite
	$(MAKE) sample-sbet

# The sample's trajectory_sbet.out (50 Hz) + smrmsg.out (10 Hz), written from its trajectory.csv alone.
sample-sbet: $(STAMP)
	$(BIN)/python scripts/sample_sbet.py $(SAMPLE)

bench: $(STAMP)
	$(BIN)/python bench/bench_simulate.py

clean:
	rm -rf $(VENV) reports/demo .pytest_cache .ruff_cache .mypy_cache

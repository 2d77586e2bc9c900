# Quick start: `make reproduce` (full run) and `make test` (test suite).
# Each creates the pinned Python 3.11 virtual environment first if missing.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
JOBS ?= 2

.PHONY: venv reproduce quick data test test-faults test-slurm mutation lint ui clean conda-env

$(BIN)/snakemake: envs/requirements.lock pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (transdyn needs Python 3.11; set PYTHON=...)"; exit 1; }
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r envs/requirements.lock
	$(BIN)/pip install --quiet --no-deps -e .
	touch $(BIN)/snakemake

venv: $(BIN)/snakemake

reproduce: venv
	$(BIN)/snakemake -j$(JOBS)

# A look at the whole pipeline in minutes; the report says its learners are not converged.
quick: venv
	$(BIN)/snakemake -j$(JOBS) --configfile workflow/config/quick.yaml

data: venv
	$(BIN)/snakemake -j$(JOBS) data

test: venv
	$(BIN)/python -m pytest -ra --durations=25 -m "not slurm and not faults"

# The end-to-end fault scenarios: kill -9 in training, track and aggregate,
# tracking outages, killed reruns (each runs snakemake several times).
test-faults: venv
	$(BIN)/python -m pytest -ra --durations=10 -m faults

# Needs root: installs slurm-wlm + munge (apt) and starts a one-node cluster.
test-slurm: venv
	$(BIN)/python -m pytest -ra -m slurm tests/test_slurm.py

# Mutation testing of the modules that decide the numbers ([tool.mutmut] in
# pyproject.toml; resumable) and the hand-written mutants mutmut cannot make,
# then the share killed per module, written to docs/mutation.md.
# MODULES="src/transdyn/evaluation/recursive.py ...": only those modules' mutants
# (mutmut's names match transdyn.evaluation.recursive.*), and only their rows
# of docs/mutation.md are replaced; the others keep their own commit and date.
MODULES ?=
mutation: venv
	$(BIN)/mutmut run --max-children $(JOBS) $(foreach m,$(MODULES),"$(subst /,.,$(patsubst src/%.py,%,$(m))).*") || true
	$(BIN)/python tests/mutation_hand.py mutants/hand.json
	$(BIN)/python tests/mutation_scores.py mutants --write docs/mutation.md $(if $(MODULES),--modules $(MODULES))

# The MLflow UI on the default store, on this machine only, without MLflow 3's
# job runner (its GenAI scorer workers hold ~2.5 GB this project never uses).
UI_PORT ?= 5000
ui: venv
	@$(BIN)/transdyn ui-links --ui http://127.0.0.1:$(UI_PORT)
	MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false $(BIN)/mlflow ui --backend-store-uri sqlite:///results/mlflow/mlflow.db \
		--host 127.0.0.1 --port $(UI_PORT) --workers 1

lint: venv
	$(BIN)/snakemake --lint

clean:
	rm -rf results .snakemake mutants

# envs/transdyn.yaml's pip pins, rewritten from the lock (its header kept)
conda-env:
	sed '/^  - pip:$$/q' envs/transdyn.yaml > envs/transdyn.yaml.new
	sed 's/^/      - /' envs/requirements.lock >> envs/transdyn.yaml.new
	mv envs/transdyn.yaml.new envs/transdyn.yaml

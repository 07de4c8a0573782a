# Two-command quick start: `make run` and `make test`. Each creates .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run test test-all bench figures clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,parallel,slurm,bench]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m evsim $(ARGS)

test: $(STAMP)
	$(PY) -m pytest -q $(ARGS)

test-all: $(STAMP)
	$(PY) -m pytest -q -m "slow or not slow" $(ARGS)

bench: $(STAMP)
	$(PY) -m benchmarks.run $(ARGS)

figures: $(STAMP)
	$(PY) -m evsim +experiment=paper_figures

clean:
	rm -rf $(VENV) .pytest_cache

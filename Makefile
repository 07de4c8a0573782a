# Two-command quick start: `make run` and `make test`. Each creates .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# single-threaded BLAS for evsim's small matrices (2-4x faster on few cores; see evsim.limit_blas_threads)
OPENBLAS_NUM_THREADS ?= 1
export OPENBLAS_NUM_THREADS

.PHONY: run test lint test-all test-pages test-ray bench docs figures clean

$(STAMP): pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,parallel,slurm,bench]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m evsim $(ARGS)

# the default suite (no scale tests, no whole-study page checks, no network) on every core
# (pytest-xdist), its 15 slowest tests listed
test: $(STAMP)
	$(PY) -m pytest -q -n auto --dist worksteal --durations=15 $(ARGS)

# ruff (its rules in pyproject.toml) and mypy over evsim/ and mechanisms/; .pre-commit-config.yaml runs the same
lint: $(STAMP)
	$(VENV)/bin/ruff check evsim mechanisms studies tests benchmarks
	$(VENV)/bin/mypy

# everything: the default suite, the scale tests and the wheel build (slow), the page checks (pages)
test-all: $(STAMP)
	$(PY) -m pytest -q -n auto --dist worksteal --durations=15 -m "slow or pages or not (slow or pages)" $(ARGS)

# the generated pages re-run by their commands and checked at the solvers' precision (evsim/precision.py)
test-pages: $(STAMP)
	$(PY) -m pytest -q -m pages $(ARGS)

# The Ray launcher pins cloudpickle<3, so it lives in its own venv (about 400 MB).
.venv-ray/.installed: pyproject.toml setup.py
	$(PYTHON) -m venv .venv-ray
	.venv-ray/bin/python -m pip install --quiet --upgrade pip
	.venv-ray/bin/python -m pip install --quiet -e ".[test,parallel,ray]"
	touch .venv-ray/.installed

test-ray: .venv-ray/.installed
	.venv-ray/bin/python -m pytest -q -m ray $(ARGS)

bench: $(STAMP)
	$(PY) -m benchmarks.run $(ARGS)

# regenerate the generated pages (docs/paper_reproduction.{md,json}, the studies' pages, docs/figures/) from the code
docs: $(STAMP)
	$(PY) -m evsim.config_reference docs/config.md
	$(PY) -m evsim +experiment=paper_figures experiment.docs_dir=docs output.progress=never
	$(PY) -m evsim +experiment=real_weeks experiment.docs_dir=docs output.progress=never
	$(PY) -m evsim +experiment=value_of_information experiment.docs_dir=docs output.progress=never
	$(PY) -m evsim +experiment=capacity_sweep experiment.docs_dir=docs output.progress=never
	$(PY) -m evsim +experiment=comms_sweep experiment.docs_dir=docs output.progress=never
	$(PY) -m evsim +experiment=misreport experiment.docs_dir=docs output.progress=never
	$(PY) -m evsim +experiment=misreport scenario=acn_jpl_week experiment.sample=10 experiment.page=misreport_acn_week \
		experiment.docs_dir=docs output.progress=never

figures: docs

clean:
	rm -rf $(VENV) .venv-ray .pytest_cache

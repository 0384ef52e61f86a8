# gaft: environment, tests, demo and benchmarks. The virtual environment lives in .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Test workers (pytest-xdist): one per core, at most 4; none on a single core. Each worker takes its share of the
# cores for its OpenMP threads (tests/conftest.py). `make test TEST_WORKERS=0` runs the suite in one process.
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); if [ $$n -gt 4 ]; then n=4; elif [ $$n -lt 2 ]; then n=0; fi; echo $$n)
PYTEST_PARALLEL := -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder

.PHONY: venv install test test-fast lint demo bench clean

venv: $(PY)

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# torch first, pinned, so that the project's requirement is already met by the CPU build.
$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,ros,deploy,cluster]'
	touch $(STAMP)

install: $(STAMP)

lint: install
	$(VENV)/bin/ruff check gaft tests bench

# The whole suite, then the reproducibility tests (marker "numerics") once more in another numeric environment:
# one thread and PyTorch's non-vectorised kernels, so that a promise which holds on one CPU only fails here.
test: install lint
	$(VENV)/bin/pytest -q $(PYTEST_PARALLEL) --durations=15
	OMP_NUM_THREADS=1 ATEN_CPU_CAPABILITY=default $(VENV)/bin/pytest -q $(PYTEST_PARALLEL) -m numerics -p no:cacheprovider

# Everything except the end-to-end runs of whole commands and studies (marker "e2e").
test-fast: install
	$(VENV)/bin/pytest -q $(PYTEST_PARALLEL) -m "not e2e"

demo: install
	$(PY) -m gaft.demo

bench: install
	@for script in bench/*.py; do echo "== $$script"; $(PY) $$script || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache

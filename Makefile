# gaft: environment, tests, demo and benchmarks. The virtual environment lives in .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv install test lint demo bench clean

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

test: install lint
	$(VENV)/bin/pytest -q

demo: install
	$(PY) -m gaft.demo

bench: install
	@for script in bench/*.py; do echo "== $$script"; $(PY) $$script || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache

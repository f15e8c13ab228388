# Set-up and the two README commands. Everything is installed from the project's own files
# into .venv; torch is pinned first so that the CPU build on local disk is taken, and every pip
# call is constrained by constraints.txt (torch==2.13.0), so no extra upgrades it to a CUDA build.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PIP := $(PY) -m pip install --quiet -c constraints.txt

.PHONY: demo test lint install clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) --upgrade pip
	$(PIP) torch==2.13.0
	$(PIP) -e '.[learn,dev,video,fast,cbf,marl,distributed]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m train.demo --out results/demo --overwrite

# The second pass runs the core and env tests again on the pure numpy path (the compiled
# backend is the default whenever numba is installed; the numpy path is the specification).
NUMPY_TESTS := tests/unicycle_env tests/safety tests/agents tests/test_properties.py

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -m "not slow" -q
	UNICYCLE_BACKEND=numpy $(PY) -m pytest -m "not slow" -q $(NUMPY_TESTS)

lint: $(STAMP)
	$(PY) -m ruff check .

clean:
	rm -rf $(VENV) results .pytest_cache

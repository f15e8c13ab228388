# Set-up and the two README commands. Everything is installed from the project's own files
# into .venv; torch is pinned first so that the CPU build on local disk is taken, and every pip
# call is constrained by constraints.txt (torch==2.13.0), so no extra upgrades it to a CUDA build.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PIP := $(PY) -m pip install --quiet -c constraints.txt

.PHONY: demo test test-fast lint install clean docs

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) --upgrade pip
	$(PIP) torch==2.13.0
	$(PIP) -e '.[learn,dev,video,fast,cbf,marl,distributed]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m unicycle_env.train.demo --out results/demo --overwrite

# The second pass runs the env and filter tests again with the numpy stages as the envs' backend
# (what an install without numba steps). The first pass already checks every numpy stage and
# every plan against the compiled ones on random inputs (tests/unicycle_env/test_stages.py) and
# replays the golden episodes on both backends, so the second pass no longer repeats the whole
# core suite.
NUMPY_TESTS := tests/unicycle_env/test_envs.py tests/unicycle_env/test_vector.py \
	tests/safety/test_filters.py

# Both passes run on TEST_WORKERS processes (pytest-xdist), one test file per worker at a time
# (--dist loadfile: a module's fixtures are built once; the Ray tests of a file share a cluster).
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest -m "not slow" -q -n $(TEST_WORKERS) --dist loadfile

# The kernels are compiled once, into numba's on-disk cache, before the workers start (each
# would otherwise compile the same kernel beside the other).
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m unicycle_env.world.warm
	$(PYTEST)
	UNICYCLE_BACKEND=numpy $(PYTEST) $(NUMPY_TESTS)

# The suite without the tests marked ray (a Ray instance) or e2e (whole commands, full paper
# episodes, fresh processes): the quick loop while working; make test (CI) runs everything.
test-fast: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m unicycle_env.world.warm
	$(PY) -m pytest -m "not slow and not ray and not e2e" -q -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy

# The documentation site (mkdocs.yml, docs/) into site/; --strict makes every warning an error.
# The API pages are read from the sources, so the docs extra is all the site needs.
docs:
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) -e '.[docs]'
	$(PY) -m mkdocs build --strict --site-dir site

clean:
	rm -rf $(VENV) results site .pytest_cache .mypy_cache

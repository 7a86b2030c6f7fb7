# Two commands do everything on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip

.PHONY: demo test lint clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

$(VENV)/.installed-demo: $(PY) setup.cfg pyproject.toml
	# the CPU build of torch first, as for the tests: the CNN+MLP comparison needs it
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[torch]'
	touch $@

$(VENV)/.installed-test: $(PY) setup.cfg pyproject.toml
	# the CPU build of torch first (a local file here); the extra's range accepts it
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[test,torch]'
	touch $@

demo: $(VENV)/.installed-demo
	$(VENV)/bin/poseflex bench

test: $(VENV)/.installed-test
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -n 2 -q

lint: $(VENV)/.installed-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

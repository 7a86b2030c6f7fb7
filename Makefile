# Two commands do everything on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip

.PHONY: demo figures test lint clean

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

# the README's figures are the report's: `poseflex bench --report` on small settings, only the parts
# that draw them (scenes, table4 and markers are text only: `poseflex bench --report DIR` has them), PNGs copied
FIGURES_DIR := build/report
FIGURES_ARGS ?= --n 10 --only frame,flex,observability,track,cnn,calib
FIGURES := frame.png cdf_G3.png cdf_G3_plus_occlusion.png observability.png track_timeline.png serial_arm.png calib_uncertainty.png
figures: $(VENV)/.installed-demo
	$(VENV)/bin/poseflex bench --report $(FIGURES_DIR) $(FIGURES_ARGS) --no-progress
	mkdir -p docs/figures
	cd $(FIGURES_DIR) && cp $(FIGURES) ../../docs/figures/
	cp $(FIGURES_DIR)/frame.png docs/demo.png

test: $(VENV)/.installed-test
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -n 2 -q

lint: $(VENV)/.installed-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

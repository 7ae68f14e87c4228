# Two commands do all set-up on a fresh machine:  `make demo`  and  `make test`.
# Each creates the virtual environment in .venv when it is missing (idempotent).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= demo_out

# Everything started from here stays on loopback and in its own DDS domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 90 + 5 )))
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache

.PHONY: venv test test-all lint demo bench clean

venv: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade "pip>=24" "setuptools>=69,<80" wheel
	$(PY) -m pip install -q -r requirements.txt -r requirements-dev.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

# The whole suite except tests marked slow (at least one end-to-end test is not slow).
# pytest exits 5 when it collected nothing: that is a failure of the suite's set-up, not a pass,
# so it is reported as such.
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -m "not slow" test; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest collected no test: the suite is broken"; fi; exit $$rc

test-all: $(STAMP)
	$(PY) -m pytest -q test

lint: $(STAMP)
	$(PY) -m ruff check .

demo: $(STAMP)
	$(PY) -m stereo_dic.cli.main demo --out $(OUT)

bench: $(STAMP)
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) build install log .numba_cache *.egg-info

# rqd: each target sets up what it needs. `make sim` runs the hybrid mission on fake hardware;
# `make test` runs the whole test suite. PYTHON must be a Python >= 3.11.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.rqd-installed

.PHONY: all venv sim test lint bench fuzz wheel-check clean

all: test

$(STAMP): pyproject.toml
	$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || \
	  { echo "rqd needs Python >= 3.11 (PYTHON=$(PYTHON))"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip 'setuptools>=77' wheel
	$(BIN)/python -m pip install -q -e '.[dev,plots]'
	touch $(STAMP)

venv: $(STAMP)

sim: $(STAMP)
	$(BIN)/rqd sim $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest $(ARGS)

# mypy does not understand setuptools' package-dir mapping, so it checks a tree of links laid
# out as the installed package is (rqd/drivers -> drivers, rqd/controllers -> controllers).
TYPECHECK := build/typecheck
lint: $(STAMP)
	$(BIN)/ruff check rqd drivers controllers tests
	rm -rf $(TYPECHECK) && mkdir -p $(TYPECHECK)/rqd
	for f in rqd/*; do ln -s "$$PWD/$$f" $(TYPECHECK)/rqd/; done
	ln -s "$$PWD/drivers" $(TYPECHECK)/rqd/drivers
	ln -s "$$PWD/controllers" $(TYPECHECK)/rqd/controllers
	cd $(TYPECHECK) && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml -p rqd

# the MPC's peers (CasADi/IPOPT, cvxpy) come with the bench extra
bench: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[bench]'
	$(BIN)/rqd bench $(ARGS)

# every harness of tests/test_faults_fuzz.py at FUZZ_EXAMPLES inputs, one at a time, niced
# (CI runs a short pass of each inside `make test`; 100 000 each takes about 2 hours here)
FUZZ_EXAMPLES ?= 100000
fuzz: $(STAMP)
	@rc=0; for t in $$($(BIN)/python -m pytest tests/test_faults_fuzz.py --collect-only -q \
	    -p no:cacheprovider | grep '::' | sed 's/\[.*//' | sort -u); do \
	  s=$$(date +%s); RQD_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) nice -n 10 $(BIN)/python -m pytest \
	    "$$t" -q -p no:cacheprovider --hypothesis-show-statistics || rc=1; \
	  echo "== $$t: $$(( $$(date +%s) - s )) s"; done; exit $$rc

# Build a wheel and import it in a fresh venv (no editable paths involved).
wheel-check: $(STAMP)
	rm -rf build/wheel-check && mkdir -p build/wheel-check
	$(BIN)/python -m pip wheel -q --no-deps -w build/wheel-check .
	$(PYTHON) -m venv build/wheel-check/venv
	build/wheel-check/venv/bin/python -m pip install -q build/wheel-check/rqd-*.whl
	cd build/wheel-check && venv/bin/python -c "import rqd.drivers, rqd.controllers, rqd.config; print('wheel imports ok:', rqd.drivers.__file__)"
	cd build/wheel-check && venv/bin/rqd config check venv/lib/python*/site-packages/rqd/configs/sim.toml

clean:
	rm -rf $(VENV) build dist *.egg-info .mypy_cache .ruff_cache .pytest_cache

# Two commands on a fresh machine: `make demo` (a short run on the built-in synthetic scene, a few
# minutes on a laptop CPU) and `make test` (the test suite but the slow end-to-end runs; `make test-all` runs them too). Both create .venv and install plgslam
# into it first. `make demo-full` runs the 100-frame demo at full settings.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TESTED := $(VENV)/.installed-test
OUT    ?= runs/demo
# torch's worker threads wait without spinning: several times faster where other jobs share the cores
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: demo demo-full test test-all bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q torch==2.13.0   # the CPU build first; the package asks only torch>=2.1
	$(BIN)/python -m pip install -q -e .
	touch $(STAMP)

$(TESTED): $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(TESTED)

demo: $(STAMP)
	$(BIN)/plgslam run demo --out $(OUT) --config demo_quick --demo-frames 40 --overwrite

demo-full: $(STAMP)
	$(BIN)/plgslam run demo --out runs/demo-full --overwrite

test: $(TESTED)
	$(BIN)/python -m pytest -q -m "not slow"

test-all: $(TESTED)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m benchmarks --device cpu --quick

clean:
	rm -rf $(VENV) runs build *.egg-info

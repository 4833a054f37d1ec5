# Two commands on a fresh machine: `make demo` (main job on the built-in synthetic scene)
# and `make test` (the test suite). Both create .venv and install plgslam into it first.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= runs/demo

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q torch==2.13.0   # the CPU build first; the package asks only torch>=2.1
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/plgslam run demo --out $(OUT) --overwrite

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m benchmarks --device cpu --quick

clean:
	rm -rf $(VENV) runs build *.egg-info

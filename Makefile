# trajcal — two commands do all the set-up: `make demo` and `make test`.
# Each creates .venv and installs the project into it when missing.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.trajcal-installed
DEMO   := demo

.PHONY: install demo twin test test-slow benchmarks clean clean-demo

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

install: $(STAMP)

## The main job on the bundled real network: build the twin city, then calibrate it.
demo: $(STAMP) $(DEMO)/twin/config.yaml
	$(BIN)/trajcal calibrate --config $(DEMO)/twin/config.yaml

$(DEMO)/twin/config.yaml: | $(STAMP)
	$(BIN)/trajcal twin --out $(DEMO)/twin --preset demo

twin: $(DEMO)/twin/config.yaml

## The test suite (SUMO, OSQP and Prefect for real; slow scale tests excluded).
test: $(STAMP)
	$(BIN)/python -m pytest

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

benchmarks: $(STAMP)
	$(BIN)/python benchmarks/bench_flow_qp.py

clean-demo:
	rm -rf $(DEMO)

clean: clean-demo
	rm -rf $(VENV) .pytest_cache *.egg-info

# trajcal — two commands do all the set-up: `make demo` and `make test`.
# Each creates .venv and installs the project into it when missing.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.trajcal-installed
DEMO   := demo

.PHONY: install demo twin lint test test-slow benchmarks clean clean-demo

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

## Lint and type checks (configured in pyproject.toml); `make test` runs them first and stops on a finding.
## ruff reads every Python file of the repository; mypy the packages.
TYPED := calibration tasks flows twincity

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy $(TYPED)

## The test suite (SUMO, OSQP and Prefect for real; slow scale tests excluded), after the checks.
test: lint
	$(BIN)/python -m pytest

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

benchmarks: $(STAMP)
	$(BIN)/python benchmarks/bench_flow_qp.py

clean-demo:
	rm -rf $(DEMO)

clean: clean-demo
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache *.egg-info

# ---------------------------------------------------------------------------------------
# Operations: a local Prefect server, a process work pool, two workers, the deployments.
# See docs/operations.md. Everything listens on 127.0.0.1; the server's database, logs and
# pid files stay in .prefect/ in the repository. Override any of these on the command line:
#   make deploy TRAJCAL_CONFIG=/data/my-city/config.yaml TRAJCAL_TIMEZONE=Europe/Paris
PREFECT_PORT        ?= 4200
PREFECT_DIR         ?= $(CURDIR)/.prefect
POOL                ?= trajcal-pool
TRAJCAL_CITY_DIR    ?= $(CURDIR)/$(DEMO)/twin
TRAJCAL_CONFIG      ?= $(TRAJCAL_CITY_DIR)/config.yaml
TRAJCAL_TIMEZONE    ?= Europe/Berlin
TRAJCAL_WEEKLY_CRON ?= 0 3 * * 1
TRAJCAL_WEEKS       ?= 4
TRAJCAL_WEEKDAYS    ?= mon,tue,wed,thu,fri
OPS_API             := http://127.0.0.1:$(PREFECT_PORT)/api

.PHONY: server pool workers deploy stop demo-partitions

# Only these targets talk to the server; `make demo` and `make test` stay in ephemeral mode.
server pool workers deploy: export PREFECT_HOME = $(PREFECT_DIR)
server pool workers deploy: export PREFECT_API_URL = $(OPS_API)
server pool workers deploy: export PREFECT_SERVER_ANALYTICS_ENABLED = false

## Start the Prefect server in the background (UI and API at http://127.0.0.1:$(PREFECT_PORT)).
server: $(STAMP)
	@mkdir -p $(PREFECT_DIR)
	@if [ -f $(PREFECT_DIR)/server.pid ] && kill -0 $$(cat $(PREFECT_DIR)/server.pid) 2>/dev/null; then \
	  echo "server already running (pid $$(cat $(PREFECT_DIR)/server.pid))"; \
	else \
	  setsid $(BIN)/prefect server start --host 127.0.0.1 --port $(PREFECT_PORT) \
	    > $(PREFECT_DIR)/server.log 2>&1 < /dev/null & echo $$! > $(PREFECT_DIR)/server.pid; \
	  echo $(PREFECT_PORT) > $(PREFECT_DIR)/server.port; \
	fi
	@for i in $$(seq 90); do \
	  $(BIN)/python -c "import urllib.request as u; u.urlopen('$(OPS_API)/health', timeout=2)" 2>/dev/null \
	    && { echo "Prefect server up: UI http://127.0.0.1:$(PREFECT_PORT), API $(OPS_API)"; exit 0; }; \
	  sleep 1; \
	done; echo "the server did not answer in 90 s; see $(PREFECT_DIR)/server.log"; exit 1

## Create (or update) the process work pool the deployments run on.
pool: $(STAMP)
	$(BIN)/prefect work-pool create $(POOL) --type process --overwrite

## Start two workers on the pool, in the background; each runs one flow at a time.
workers: $(STAMP)
	@mkdir -p $(PREFECT_DIR)
	@for i in 1 2; do \
	  pid=$(PREFECT_DIR)/worker-$$i.pid; \
	  if [ -f $$pid ] && kill -0 $$(cat $$pid) 2>/dev/null; then echo "worker $$i already running"; continue; fi; \
	  setsid $(BIN)/prefect worker start --pool $(POOL) --type process --name trajcal-worker-$$i --limit 1 \
	    > $(PREFECT_DIR)/worker-$$i.log 2>&1 < /dev/null & echo $$! > $$pid; \
	  echo "worker $$i started (log $(PREFECT_DIR)/worker-$$i.log)"; \
	done

## Register the deployments trajcal-calibrate and trajcal-weekly (deployments/prefect.yaml) for
## the city of TRAJCAL_CONFIG: the form's defaults are that file's values.
deploy: $(STAMP)
	cd $(CURDIR) && $(BIN)/trajcal deploy --config "$(abspath $(TRAJCAL_CONFIG))" --timezone "$(TRAJCAL_TIMEZONE)" \
	  --cron "$(TRAJCAL_WEEKLY_CRON)" --weeks $(TRAJCAL_WEEKS) --weekdays "$(TRAJCAL_WEEKDAYS)"

## Cancel the pool's running flow runs (their processes and SUMO runs end, the runs end Cancelled),
## then stop the workers (SIGINT, as Ctrl-C does) and the server; SIGKILL what is left after 10 s.
stop: export PREFECT_HOME = $(PREFECT_DIR)
stop:
	@if [ -f $(PREFECT_DIR)/server.pid ] && kill -0 $$(cat $(PREFECT_DIR)/server.pid) 2>/dev/null; then \
	  port=$$(cat $(PREFECT_DIR)/server.port 2>/dev/null || echo $(PREFECT_PORT)); \
	  PREFECT_API_URL=http://127.0.0.1:$$port/api $(BIN)/trajcal stop-runs --pool $(POOL) \
	    || echo "could not cancel the pool's runs; stopping anyway"; \
	fi
	@stop_group() { \
	  pids=""; \
	  for name in "$$@"; do \
	    f=$(PREFECT_DIR)/$$name.pid; [ -f $$f ] || continue; p=$$(cat $$f); rm -f $$f; \
	    case $$name in server) sig=TERM;; *) sig=INT;; esac; \
	    kill -s $$sig -- -$$p 2>/dev/null && pids="$$pids $$p" && echo "stopping $$name (pid $$p)"; \
	  done; \
	  for i in $$(seq 20); do \
	    alive=""; for p in $$pids; do kill -s 0 -- -$$p 2>/dev/null && alive="$$alive $$p"; done; \
	    [ -z "$$alive" ] && return 0; sleep 0.5; \
	  done; \
	  for p in $$alive; do kill -s KILL -- -$$p 2>/dev/null; done; return 0; \
	}; \
	stop_group worker-1 worker-2; stop_group server

## Split the demo twin's trips into daily partitions, the feed the weekly deployment reads.
demo-partitions: $(STAMP) $(DEMO)/twin/config.yaml
	$(BIN)/trajcal partitions --config $(DEMO)/twin/config.yaml --replace --weeks 2 $(DEMO)/twin/input/trips.parquet

# Two commands for a fresh machine: `make demo` (the paper's experiments on the simulated rig)
# and `make test`. Both bootstrap the venv in .venv/ (idempotent: redone only when
# requirements.txt or setup.py change).
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Loopback-only DDS; every process here picks its own domain unless the caller set one.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1
export MPLBACKEND := Agg
DEMO_ARGS ?=
TEST_ARGS ?=

.PHONY: demo test bench lint venv clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py package.xml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
	$(PY) -m pip install --quiet -r requirements.txt 2>&1 | grep -v '^WARNING: Location' ; test $${PIPESTATUS[0]} -eq 0
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e . 2>&1 | grep -v '^WARNING: Location' ; test $${PIPESTATUS[0]} -eq 0
	@touch $(STAMP)

# The paper's four experiments on the ROS 2 graph (separate processes over DDS, real time,
# about 2 minutes), one rosbag per experiment; DEMO_ARGS=--lockstep runs them in-process.
demo: $(STAMP)
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-$$(( RANDOM % 200 + 10 ))} $(VENV)/bin/tensegrity-experiment paper $(if $(findstring --lockstep,$(DEMO_ARGS)),,--record) $(DEMO_ARGS)

# Every layer of test/; one of them: make test TEST_ARGS='-m unit' (test/README.md). Without
# TEST_ARGS the unit layer (no ROS, nothing timed) runs first on every core (pytest-xdist, one
# file per worker: its module fixtures are built once), then the layers that run ROS graphs
# in real time run alone, as they must; the exit status is the first failure's.
UNIT_JOBS ?= auto
test: $(STAMP)
ifeq ($(strip $(TEST_ARGS)),)
	$(PY) -m pytest test/unit -n $(UNIT_JOBS) --dist loadfile; unit=$$?; \
	$(PY) -m pytest --ignore=test/unit; rest=$$?; \
	if [ $$unit -ne 0 ]; then exit $$unit; fi; exit $$rest
else
	$(PY) -m pytest $(TEST_ARGS)
endif

bench: $(STAMP)
	$(PY) -m bench $(BENCH_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build install log runs

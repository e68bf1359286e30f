# Set-up, build, test and the main job, from nothing, idempotently.
#   make demo   the paper end to end through the running graph -> results/
#   make test   lint + every test (what .ci/run calls)
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help

PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
BUILD_STAMP := install/.built
# The venv is the ROS underlay (README "Two commands"): ament and CMake find the Jazzy wheels' share/ there.
ROS_ENV := PATH="$(CURDIR)/$(VENV)/bin:$$PATH" AMENT_PREFIX_PATH="$(CURDIR)/$(VENV)" \
	CMAKE_PREFIX_PATH="$(CURDIR)/$(VENV)" PYTHONWARNINGS=ignore::DeprecationWarning:setuptools
# What a user sources in a shell (README): the venv underlay + install/setup.bash.
RUN := bash -c 'source tools/ros_env.bash && exec "$$@"' run
PKG_SOURCES := $(shell find src -type f -not -name '*.pyc' -not -path '*/__pycache__/*' -not -path '*.egg-info*' 2>/dev/null)

.PHONY: help venv build test lint pytest demo readme bench soak clean distclean

help:
	@echo 'make demo   - set up, build and run the main job (writes results/)'
	@echo 'make test   - set up, build, lint and run every test'
	@echo 'make build  - set up and colcon build into install/'
	@echo 'make readme - write the figures of the last make demo (results/) into README.md'
	@echo 'make bench  - benchmarks: per-sample cost, graph throughput, hardware loop rate'
	@echo 'make soak   - SOAK_S seconds (default 3600) of faults on a running graph'
	@echo 'make clean  - remove build/, install/, log/, results/ (distclean: also .venv)'

# Installed by uv (pinned in constraints.txt, itself installed by pip): it installs the
# ~200 pinned wheels in ~10 s where pip took 48 s of a fresh clone's set-up; where uv cannot
# reach an index (it reads no pip.conf), pip installs them as before.
# Byte-compiled here, on both cores (uv compiles nothing unless asked; pip's own compile was
# one process, 18 of its 48 s), and never left to the first import: where PYTHONDONTWRITEBYTECODE is set (as on the
# development VM) nothing is cached then, and every process compiled what it imported at
# every start, 2-4 s for one that imports python-control. compileall's exit status is not
# checked: a package may ship a template that is not Python (pip ignores those as well).
$(STAMP): requirements.txt constraints.txt tools/check_platform.sh
	@tools/check_platform.sh $(PYTHON)
	@test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	@echo '[setup] installing pinned dependencies into $(VENV) (uv; pip where uv cannot)'
	@$(VPY) -m pip install --quiet --disable-pip-version-check uv -c constraints.txt 2>&1 \
		| { grep -v 'is ignored: it is neither' || true; } || true
	@{ test -x $(VENV)/bin/uv && $(VENV)/bin/uv pip install --quiet --python $(VPY) \
		-r requirements.txt -c constraints.txt; } || { echo '[setup] uv could not install them (no index it can reach?): pip, about a minute'; \
		$(VPY) -m pip install --quiet --disable-pip-version-check --no-compile \
		-r requirements.txt -c constraints.txt 2>&1 | { grep -v 'is ignored: it is neither' || true; }; }
	@$(VPY) -m compileall -qq -j 0 $(VENV)/lib || true
	@touch $@

venv: $(STAMP)

$(BUILD_STAMP): $(STAMP) $(PKG_SOURCES)
	@mkdir -p log
	@echo '[build] colcon build -> install/'
	@$(ROS_ENV) colcon --log-base log build --base-paths src --event-handlers console_cohesion- \
		summary+ --cmake-args -DPython3_EXECUTABLE="$(CURDIR)/$(VPY)" -DBUILD_TESTING=OFF \
		> log/colcon-build.txt 2>&1 || { mkdir -p log; tail -40 log/colcon-build.txt; exit 1; }
	@tail -3 log/colcon-build.txt
	@$(VPY) -m compileall -qq -j 0 install || true
	@touch $@

build: log $(BUILD_STAMP)

log:
	@mkdir -p log

lint: $(STAMP)
	@echo '[lint] ruff (ROS 2 style: 99 columns, single quotes; imports, pyupgrade, C901 <= 10)'
	@$(VENV)/bin/ruff check src tests tools benchmarks
	@echo '[lint] mypy --strict on every package under src/ (mypy.ini)'
	@$(VENV)/bin/mypy

pytest: build
	@$(RUN) $(VPY) -m pytest tests $(PYTEST_ARGS)

test: lint pytest

demo: build
	@$(RUN) $(VPY) -m piezo_bringup.paper_demo --out results $(DEMO_ARGS)

# README.md's figures block from the last make demo's report (never typed by hand).
readme: build
	@$(RUN) $(VPY) -m piezo_bringup.readme_figures results/report.json --readme README.md

# Figures, not pass/fail: speed is measured here, never asserted in timed tests.
bench: build
	@echo '[bench] per-sample cost of the core, LSQ vs PSO'
	@$(RUN) $(VPY) benchmarks/bench_core.py
	@echo '[bench] the best feedback of the last make demo on a stage 10 % / 3 % off its model'
	@$(RUN) $(VPY) benchmarks/bench_robustness.py
	@echo '[bench] graph throughput vs bare rclpy ping-pong'
	@$(RUN) $(VPY) benchmarks/bench_graph.py 2>&1 | grep -v '^\[INFO\]'
	@echo '[bench] learning at 5, 10 and 20 kHz on the offline plant: identify, design, learn'
	@$(RUN) $(VPY) benchmarks/bench_learning_rates.py
	@echo '[bench] wall-clock rate of driver + compensation: topic loop, then the fast loop per backend'
	@$(RUN) $(VPY) benchmarks/bench_hardware_rate.py --topic-loop --rates 1000 2000 2>&1 \
		| grep -v '^\[\(INFO\|WARN\|ERROR\)\]'
	@for b in fake sim iio; do $(RUN) $(VPY) benchmarks/bench_hardware_rate.py --backend $$b \
		--rates 1000 5000 10000 20000 --seconds 10 --json 2>&1 \
		| grep -v '^\[\(INFO\|WARN\|ERROR\)\]'; done
	@echo '[bench] the fast loop of a stage of 1, 2 and 3 axes at 10 kHz (stage setpoints alternating at 10 kHz), each beside a bare loop'
	@for b in fake sim; do $(RUN) $(VPY) benchmarks/bench_hardware_rate.py --backend $$b \
		--axes 1 2 3 --rates 10000 --seconds 15 --stage-setpoints-hz 10000; done

SOAK_S ?= 3600
# Not part of `make test`: SOAK_S seconds each, a fault every 5 s: the lockstep graph and the
# topic loop (soak), then the hardware default, the fast loop in its process (soak_hardware),
# then a two-axis stage as run_hardware --axes x,y runs it with hardware.yaml (drivers, nodes,
# one loop process for both axes), faults on x and y (soak_stage --runtime loop_process).
soak: build
	@$(RUN) $(VPY) -u -m piezo_bringup.soak --duration-s $(SOAK_S) 2>&1 | \
		grep --line-buffered -v '^\[INFO\]\|^\[WARN\]\|^\[ERROR\]'
	@$(RUN) $(VPY) -u -m piezo_bringup.soak_hardware --duration-s $(SOAK_S) 2>&1 | \
		grep --line-buffered -v '^\[INFO\]\|^\[WARN\]\|^\[ERROR\]'
	@$(RUN) $(VPY) -u -m piezo_bringup.soak_stage --runtime loop_process \
		--duration-s $(SOAK_S) 2>&1 | grep --line-buffered -v '^\[INFO\]\|^\[WARN\]\|^\[ERROR\]'

clean:
	rm -rf build install log results .pytest_cache

distclean: clean
	rm -rf $(VENV)

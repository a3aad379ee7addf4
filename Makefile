# The two commands of the README: `make demo` and `make test`. Both set up what they need.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
VENV ?= .venv
ENV := source scripts/env.sh
# What colcon builds from; a change in any of these rebuilds the workspace.
WORKSPACE_SOURCES := $(shell find src config -not -path '*/__pycache__*' \( -type f -o -type l \))
DEMO_SECONDS ?= 20

# The real ros2 command line (ros2cli, launch) for the pip path: from ../shared/ros2-tools when it
# is there (CI and every developer have it); apt ROS has it already. Without it the CLI tests skip.
ROS2_TOOLS ?= ../shared/ros2-tools
ROS2_TOOLS_STAMP := $(if $(filter jazzy,$(ROS_DISTRO)),,$(if $(wildcard $(ROS2_TOOLS)/install.sh),$(VENV)/.polsun-ros2-tools))

.PHONY: build tools lint test demo reproduce bench clean

build: install/.polsun-built

$(VENV)/.polsun-bootstrap: requirements/python.txt requirements/ros-jazzy-wheels.txt requirements/constraints.txt scripts/bootstrap.sh scripts/fix_wheel_cmake_paths.py
	VENV=$(VENV) scripts/bootstrap.sh

install/.polsun-built: $(VENV)/.polsun-bootstrap $(WORKSPACE_SOURCES)
	$(ENV) && colcon build --symlink-install --event-handlers console_direct- console_start_end+
	touch $@

tools: build $(ROS2_TOOLS_STAMP)

$(VENV)/.polsun-ros2-tools: $(VENV)/.polsun-bootstrap $(wildcard $(ROS2_TOOLS)/install.sh $(ROS2_TOOLS)/wheels/*)
	$(ROS2_TOOLS)/install.sh $(VENV)
	touch $@

# ruff over everything; mypy strict on polsun_core, normal on the rest (pyproject.toml).
lint: build
	$(ENV) && ruff check src test bench scripts \
	  && mypy src/polsun_core/polsun_core \
	  && mypy src/polsun_common/polsun_common src/polsun_driver/polsun_driver src/polsun_estimator/polsun_estimator

test: build tools lint
	$(ENV) && python -m pytest $(PYTEST_ARGS)

demo: build
	$(ENV) && python scripts/demo.py --seconds $(DEMO_SECONDS)

# The seed's turntable experiment: docs/seed_reproduction.md and docs/figures/seed_*.png.
reproduce: build
	$(ENV) && python scripts/reproduce_seed.py

# Every figure the README quotes (about 35 minutes on 2 cores, half of it valgrind's count of
# stage_instructions; run on an otherwise idle machine).
bench: build
	$(ENV) && python bench/estimator_accuracy.py && python bench/estimator_throughput.py --repeat 3 \
	  && python bench/can_load.py && python bench/cycle_cost.py && python bench/stage_instructions.py \
	  && python bench/cycle_cost_against.py 6a8a646 && python bench/cold_cycle.py \
	  && python bench/chain_load.py \
	  && python bench/chain_load.py --composed && python bench/soak_memory.py \
	  && python bench/process_bag_throughput.py && python bench/heading_accuracy.py \
	  && python bench/attitude_accuracy.py

clean:
	rm -rf build install log

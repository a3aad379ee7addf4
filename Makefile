# The two commands of the README: `make demo` and `make test`. Both set up what they need; so does
# `make demo-camera` (docs/camera.md).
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

.PHONY: build tools lint test demo demo-camera reproduce bench clean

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
	  && mypy src/polsun_common/polsun_common src/polsun_driver/polsun_driver src/polsun_estimator/polsun_estimator \
	       src/polsun_camera/polsun_camera

# pytest in parallel worker processes (pytest-xdist), each on a DDS domain of its own
# (test/nodes/conftest.py); PYTEST_WORKERS=0 runs it in one process.
PYTEST_WORKERS ?= 3

test: build tools lint
	$(ENV) && python -m pytest -n $(PYTEST_WORKERS) $(PYTEST_ARGS)

demo: build
	$(ENV) && python scripts/demo.py --seconds $(DEMO_SECONDS)

# The polarization camera: the simulated camera through the camera node, per frame the blocks
# measured and the noise measured from the frames (docs/camera.md).
demo-camera: build
	$(ENV) && python scripts/demo_camera.py --seconds $(DEMO_SECONDS)

# The seed's turntable experiment: docs/seed_reproduction.md and docs/figures/seed_*.png.
reproduce: build
	$(ENV) && python scripts/reproduce_seed.py

# Every table in the docs, rewritten from the benchmarks' own output (bench/update_docs.py; about
# an hour on 2 cores, a third of it valgrind's instruction counts), and the compass's page with
# its figure. Run on an otherwise idle machine.
bench: build
	$(ENV) && python bench/update_docs.py && python bench/heading_accuracy.py

clean:
	rm -rf build install log

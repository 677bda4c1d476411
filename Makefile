# Two commands do all the set-up: `make demo` (the main job) and `make test` (the test suite).
# Each creates .venv and installs the pinned dependencies on first use.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.torquewatch-installed

.PHONY: demo test test-slow bench bench-isas clean ros-path

demo: $(STAMP)
	$(BIN)/torquewatch demo --out demo-output

# two workers (the machine's 2 cores); the live-ROS tests stay together on one of them (xdist_group "ros")
test: $(STAMP) ros-path
	$(BIN)/python -m pytest -n 2 --dist loadgroup --durations=10

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

bench: $(STAMP)
	$(BIN)/torquewatch bench

# the README's speed tables: three bench runs per instruction set this CPU supports, medians
bench-isas: $(STAMP)
	$(BIN)/python scripts/bench-isas.py 3

# Debian's ROS 1 Python packages (rospy, message classes), when installed (scripts/install-system-deps.sh
# --ros), are made importable in the venv after its own packages
ros-path: $(STAMP)
	@$(BIN)/python scripts/ros-path.py

$(STAMP): pyproject.toml CMakeLists.txt src/torquewatch/_kernels.cpp src/torquewatch/_kernels_wide.cpp src/torquewatch/_chain.hpp \
          src/torquewatch/_arrays.hpp \
          src/torquewatch/sim/_servo.cpp scripts/install-system-deps.sh
	bash scripts/install-system-deps.sh $(PYTHON)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test,ray]'
	touch $@

clean:
	rm -rf $(VENV) build demo-output

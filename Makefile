# The two commands a newcomer needs: `make demo` and `make test`.
# Both do all the setup they need on a fresh clone (tools/setup_env.sh is
# idempotent: seconds when nothing changed).
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 1

.PHONY: setup test lint demo clean

setup:
	@tools/setup_env.sh

# The lint runs first: a tree with unused imports or undefined names is not green.
# test_fleet_dds.py runs in a pytest process of its own. It timed out at its first step after the
# rest of the suite in one process, and once in its own process too: the likely cause is a lost
# best-effort image (the node's camera QoS), so the test now resends a step's frames when the
# node's diagnostics say that image never arrived.
test: lint
	$(PY) -m pytest -q --ignore=test/ros/fleet/test_fleet_dds.py
	$(PY) -m pytest -q test/ros/fleet/test_fleet_dds.py

# Mechanical checks (ruff.toml): unused imports/variables, undefined names, syntax.
lint: setup
	.venv/bin/ruff check .

demo: setup
	$(PY) -m airloop_ros.replay.demo

clean:
	rm -rf build .venv

# The two commands a newcomer needs: `make demo` and `make test`.
# Both do all the setup they need on a fresh clone (tools/setup_env.sh is
# idempotent: seconds when nothing changed).
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 1

.PHONY: setup test lint demo clean

setup:
	@tools/setup_env.sh

# The lint runs first: a tree with unused imports or undefined names is not green.
# test_fleet_dds.py runs in a pytest process of its own: after the rest of the suite in one
# process it timed out at its first step in two fresh-clone runs (it passes alone and after
# test/ros's other files; the interaction is not yet found).
test: lint
	$(PY) -m pytest -q --ignore=test/ros/test_fleet_dds.py
	$(PY) -m pytest -q test/ros/test_fleet_dds.py

# Mechanical checks (ruff.toml): unused imports/variables, undefined names, syntax.
lint: setup
	.venv/bin/ruff check .

demo: setup
	$(PY) -m airloop_ros.demo

clean:
	rm -rf build .venv

# The two commands a newcomer needs: `make demo` and `make test`.
# Both do all the setup they need on a fresh clone (tools/setup_env.sh is
# idempotent: seconds when nothing changed).
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 1

.PHONY: setup test lint demo clean

setup:
	@tools/setup_env.sh

# The lint runs first: a tree with unused imports or undefined names is not green.
test: lint
	$(PY) -m pytest -q

# Mechanical checks (ruff.toml): unused imports/variables, undefined names, syntax.
lint: setup
	.venv/bin/ruff check .

demo: setup
	$(PY) -m airloop_ros.demo

clean:
	rm -rf build .venv

# The two commands a newcomer needs: `make demo` and `make test`.
# Both do all the setup they need on a fresh clone (tools/setup_env.sh is
# idempotent: seconds when nothing changed).
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 1

.PHONY: setup test demo clean

setup:
	@tools/setup_env.sh

test: setup
	$(PY) -m pytest -q

demo: setup
	$(PY) -m airloop_ros.demo

clean:
	rm -rf build .venv

"""Benchmark scripts: speed, memory and the paper's / the issues' experiments (never timed tests).

Most are run as files (``.venv/bin/python bench/bench_x.py``); the ones an issue names as a module
run as ``python -m bench.<name>`` (``bench.sessions``, ``bench.cross_season``).
"""

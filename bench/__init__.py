"""Benchmark scripts: speed, memory and the paper's / the issues' experiments (never timed tests).

Each runs from the repository root as a module, ``.venv/bin/python -m bench.<name> --help``; they import
one another and the project as packages (no ``sys.path`` changes). What they share lives here once:
:mod:`bench.results` (strict-JSON values, atomic result files), :mod:`bench.process_memory` (RSS),
:mod:`bench.process_stat` (CPU seconds, child processes), :mod:`bench.seed_runs` (argument checks, a ROS
domain of their own, a work folder per seed); the demo's ground-truth rule is
``airloop_ros.replay.scoring.GT_DIST_M`` / ``GT_YAW_DEG``.
"""

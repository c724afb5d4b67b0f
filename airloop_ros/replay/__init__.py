"""Replaying bags through nodes and backends over DDS (``bag_replay``), scoring a replay against the
synthetic world's ground truth (``scoring``), and ``make demo`` (``demo``, ``demo_next_day``):
``python -m airloop_ros.replay.demo``.
"""

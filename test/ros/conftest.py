"""Fixtures for node tests: real rclpy over DDS, in-process node + probe, always cleaned up.

The repository conftest has already put a ROS_DOMAIN_ID of this run's own in the
environment (before any rclpy.init). Helpers live in ``airloop_ros.testing``.
"""

from __future__ import annotations

import pytest


@pytest.fixture
def ros():
    # Only the tests that talk DDS need ROS and the built interface package.
    pytest.importorskip("rclpy")
    pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed (tools/setup_env.sh)")
    from airloop_ros.testing import RosHarness
    h = RosHarness()
    try:
        yield h
    finally:
        h.close()

"""Console entry point ``airloop_node``: ``airloop_node --ros-args --params-file airloop.yaml``
(the process life cycle is :func:`airloop_ros.ros.process.run`).
"""

from __future__ import annotations

import sys

from rclpy.executors import SingleThreadedExecutor

from airloop_ros.ros.process import run


def _airloop_node():
    from airloop_ros.loop_node.node import AirLoopNode  # imported late: torch start-up after argument errors
    return AirLoopNode()


def main(argv: list[str] | None = None) -> int:
    # One executor thread: callbacks only decode and enqueue, and blocking services run on the
    # node's service thread (airloop_ros/ros/service_worker.py says why not a MultiThreadedExecutor).
    return run("airloop_node", _airloop_node, SingleThreadedExecutor, argv)


if __name__ == "__main__":
    sys.exit(main())

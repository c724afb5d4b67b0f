"""Console entry point ``airloop_node``: ``airloop_node --ros-args --params-file airloop.yaml``."""

from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor


def main(argv: list[str] | None = None) -> int:
    rclpy.init(args=sys.argv if argv is None else argv)
    node = None
    executor = None
    try:
        from .node import AirLoopNode  # imported late: torch start-up after argument errors

        try:
            node = AirLoopNode()
        except Exception as exc:  # bad parameters / unreadable state file: say what and exit non-zero
            rclpy.logging.get_logger("airloop_node").fatal(f"cannot start: {type(exc).__name__}: {exc}")
            return 1
        # Threads: image, odometry, services, diagnostics callbacks can run side by side.
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=5.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

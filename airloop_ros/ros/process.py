"""The process life cycle every executable of this package shares (:func:`run`): rclpy start-up, a
node that cannot start exits 1 naming why, a WARN for each parameter it was given but does not have
(:mod:`airloop_ros.ros.param_check`), spin until Ctrl-C or shutdown, then a clean shutdown.
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from airloop_ros.ros.param_check import warn_parameter_problems

__all__ = ["run"]


def run(name: str, make_node: Callable[[], object], make_executor: Callable[[], Executor],
        argv: list[str] | None = None) -> int:
    """Start rclpy with ``argv`` (default ``sys.argv``), build the node, spin it; the exit status.

    ``make_node`` runs after ``rclpy.init`` (so heavy imports come after argument errors);
    an exception from it is logged as fatal under ``name`` and gives 1. Destroying the node
    (``destroy_node``) does its final save (:mod:`airloop_ros.ros.lifecycle`).
    """
    rclpy.init(args=sys.argv if argv is None else argv)
    node = None
    executor = None
    try:
        try:
            node = make_node()
        except Exception as exc:  # bad parameters / unreadable state file: say what and exit non-zero
            rclpy.logging.get_logger(name).fatal(f"cannot start: {type(exc).__name__}: {exc}")
            return 1
        warn_parameter_problems(node, sys.argv if argv is None else argv)
        executor = make_executor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        # Ctrl-C shut the context down while the executor was building its wait set: rclpy
        # raises this instead of ExternalShutdownException. Any other RCLError is real.
        if rclpy.ok():
            raise
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=5.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0

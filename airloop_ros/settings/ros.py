"""A table's entries as ROS sees them: the ParameterDescriptor each is declared with, and which
``ros2 param set`` changes a running node takes (validated as at start)."""

from __future__ import annotations

from typing import Any

from airloop_ros.settings.spec import ParamSpec
from airloop_ros.settings.validate import validate

__all__ = ["ros_descriptor", "runtime_changes"]


def runtime_changes(params, runtime: frozenset, specs: tuple[ParamSpec, ...] | None = None,
                    restart: str = "a restart") -> tuple[dict[str, Any], str]:
    """What a ``ros2 param set`` (rclpy ``Parameter`` objects) may change on a running node:
    (validated name -> value, "") when every one is in ``runtime``; ({}, the reason) for the first
    that is not (it needs ``restart``) or fails validation as at start. rclpy's ``use_sim_time`` passes."""
    taken = {}
    for prm in params:
        if prm.name == "use_sim_time":
            continue
        if prm.name not in runtime:
            return {}, (f"{prm.name} is read at start: changing it needs {restart} (changeable at runtime: "
                        f"{', '.join(sorted(runtime))})")
        try:
            taken[prm.name] = validate({prm.name: prm.value}, specs)[prm.name]
        except (KeyError, TypeError, ValueError) as exc:
            return {}, str(exc)
    return taken, ""


def ros_descriptor(spec: ParamSpec, runtime: bool):
    """The rcl_interfaces ParameterDescriptor of ``spec``: description (saying whether a running node
    takes a change), range, choices. Not read_only: the node's set-parameters callback refuses a
    change it cannot take, saying why."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    text = spec.description
    if spec.choices:
        text += f" One of: {', '.join(spec.choices)}."
    text += " Changeable at runtime." if runtime else " Read at start (a change needs a restart)."
    d = ParameterDescriptor(description=text, read_only=False)
    if spec.min is not None and not isinstance(spec.default, bool):
        if isinstance(spec.default, int):
            d.integer_range = [IntegerRange(from_value=int(spec.min), to_value=int(spec.max), step=1)]
        elif isinstance(spec.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(spec.min), to_value=float(spec.max),
                                                         step=0.0)]
    if spec.choices:
        d.additional_constraints = f"one of {list(spec.choices)}"
    return d

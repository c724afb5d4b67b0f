"""The documented example parameter file (airloop_ros/config/airloop.yaml), generated from the table:
every parameter with its default, its description, choices and range, nested by its dotted name."""

from __future__ import annotations

from airloop_ros.settings.table import PARAMS

__all__ = ["yaml_text"]

# The header is part of the shipped file, byte for byte: it names the command that regenerates it.
_HEADER = """\
# airloop_node parameters: every one, with its default and what it does.
#   airloop_node --ros-args --params-file airloop_ros/config/airloop.yaml
#   (or: .venv/bin/python -m airloop_ros.loop_node.main --ros-args --params-file ...)
# Generated from airloop_ros/settings/ (python -m airloop_ros.settings > this file);
# test/ros/settings/test_params.py checks the two agree. Read at start (configure); the
# thresholds and gates in settings.RUNTIME may also change with ros2 param set,
# the others refuse a change that needs a restart. use_sim_time makes the node clock
# follow /clock; image and odometry stamps always come from the message headers.
# Keyed /** so it applies under any namespace and node name (-r __ns:=/robot1,
# -r __node:=x); input topics are relative and move with the namespace.
# Presets for typical set-ups beside this file (synthetic.yaml, indoor_robot.yaml,
# car.yaml) set only what differs from these defaults: --params-file car.yaml.
"""


def yaml_text() -> str:
    """The documented example parameter file (airloop_ros/config/airloop.yaml)."""
    import json
    import textwrap

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        return json.dumps(v) if isinstance(v, str) else repr(v)

    def num(x, like):
        return str(int(x)) if isinstance(like, int) else f"{x:g}"

    lines = [_HEADER.rstrip("\n"), "/**:", "  ros__parameters:", "    use_sim_time: false"]
    group = sub = None
    for p in PARAMS:
        parts = p.name.split(".")
        top = parts[0] if len(parts) > 1 else None
        if top != group:
            group, sub = top, None
            if top:
                lines.append(f"    {top}:")
        if len(parts) == 3 and sub != parts[1]:
            sub = parts[1]
            lines.append(f"      {sub}:")
        indent = "    " + "  " * (len(parts) - 1)
        text = p.description
        if p.choices:
            text += f" One of: {', '.join(p.choices)}."
        if p.min is not None and not isinstance(p.default, bool):
            text += f" Range [{num(p.min, p.default)}, {num(p.max, p.default)}]."
        lines += [f"{indent}# {line}" for line in textwrap.wrap(text, 98 - len(indent))]
        lines.append(f"{indent}{parts[-1]}: {value(p.default)}")
    return "\n".join(lines) + "\n"

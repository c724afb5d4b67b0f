"""Parameters a node was given but does not have: a WARN at start, naming each and the nearest known name.

rclpy applies, from every ``--params-file`` and ``-p``, only the keys under a section
that matches the node (``/**``, its name, its fully qualified name, with ``*`` / ``**``
wildcards) and keeps quiet about the rest, and a key that is misspelt under the right
section is ignored just as quietly. Both leave a robot running on defaults its operator
thinks they changed. :func:`warn_parameter_problems` (called by
:func:`airloop_ros.ros.process.run` for every node of this package) says so once at start.
"""

from __future__ import annotations

import difflib
import re
from typing import Iterable

import yaml

__all__ = ["params_files", "section_matches", "unknown_parameters", "warn_parameter_problems"]


def params_files(argv: Iterable[str]) -> list[str]:
    """The ``--params-file`` paths among the ROS arguments of ``argv``, in order."""
    out, ros, args = [], False, list(argv)
    for i, a in enumerate(args):
        if a == "--ros-args":
            ros = True
        elif a == "--":
            ros = False
        elif ros and a == "--params-file" and i + 1 < len(args):
            out.append(args[i + 1])
    return out


def section_matches(key: str, fqn: str) -> bool:
    """Whether a params file's top-level ``key`` applies to the node ``fqn`` (``/ns/name``), by ROS 2's
    rules: ``/**`` every node; ``*`` one name token; ``**`` any number; a key without a leading
    slash is the node's name alone (``name``) or a path below the root."""
    parts = [p for p in key.strip().split("/") if p]
    target = [p for p in fqn.split("/") if p]
    if not key.startswith("/") and len(parts) == 1 and parts[0] not in ("*", "**"):
        return parts[0] == target[-1] if target else False
    pattern = ""
    for k, p in enumerate(parts):
        if p == "**":
            pattern += "(/[^/]+)*"
        else:
            pattern += "/" + re.escape(p).replace(r"\*", "[^/]*")
    return re.fullmatch(pattern, "/" + "/".join(target)) is not None


def unknown_parameters(given: Iterable[str], known: Iterable[str]) -> list[tuple[str, str | None]]:
    """(given name, nearest known name or None) for each given name the node does not have."""
    known = sorted(set(known))
    return [(g, (difflib.get_close_matches(g, known, n=1, cutoff=0.6) or [None])[0])
            for g in sorted(set(given)) if g not in known]


def _file_problems(path: str, fqn: str) -> list[str]:
    try:
        with open(path) as f:
            doc = yaml.safe_load(f)
    except (OSError, yaml.YAMLError):
        return []   # rclpy itself refuses an unreadable file before the node exists
    if not isinstance(doc, dict) or not doc:
        return [f"params file {path} holds no node sections"]
    if any(section_matches(str(k), fqn) for k in doc):
        return []
    return [f"params file {path} has no section for this node ({fqn}): its sections "
            f"{sorted(str(k) for k in doc)[:8]} apply to other nodes, so none of its values were used "
            "(key it '/**:' or by this node's name)"]


def warn_parameter_problems(node, argv: Iterable[str]) -> list[str]:
    """WARN (the node's logger) for each parameter it was given but does not declare, with the
    nearest declared name, and for each params file that has no section for it; returns the lines."""
    # rclpy keeps what the command line and params files set for this node in _parameter_overrides
    # (no public accessor in Jazzy's rclpy 7.1); without it only the files are checked.
    given = getattr(node, "_parameter_overrides", {}) or {}
    declared = [name for name in getattr(node, "_parameters", {})]
    lines = []
    for name, near in unknown_parameters(given, declared):
        lines.append(f"parameter {name!r} is not a parameter of this node; ignored"
                     + (f" (did you mean {near!r}?)" if near else ""))
    for path in params_files(argv):
        lines += _file_problems(path, node.get_fully_qualified_name())
    for line in lines:
        node.get_logger().warning(line)
    return lines

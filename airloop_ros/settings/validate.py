"""Checking parameter values against a table (types, ranges, choices, the memory's size) and reading
ROS parameter files into flat dotted names."""

from __future__ import annotations

from typing import Any

from airloop_ros.settings.spec import ParamSpec, defaults
from airloop_ros.settings.table import BY_NAME, PARAMS

__all__ = ["check_memory_fits", "read_params_file", "validate"]


def validate(values: dict[str, Any], specs: tuple[ParamSpec, ...] | None = None) -> dict[str, Any]:
    """Defaults overridden by ``values``; KeyError/TypeError/ValueError name the bad parameter.
    ``specs``: another node's table (the backend's), default this node's :data:`PARAMS`."""
    by_name = BY_NAME if specs is None else {p.name: p for p in specs}
    out = defaults(PARAMS if specs is None else specs)
    for name, v in values.items():
        spec = by_name.get(name)
        if spec is None:
            raise KeyError(f"unknown parameter {name!r}")
        d = spec.default
        if isinstance(d, bool):
            if not isinstance(v, bool):
                raise TypeError(f"parameter {name} must be a bool, got {v!r}")
        elif isinstance(d, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"parameter {name} must be an integer, got {v!r}")
        elif isinstance(d, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"parameter {name} must be a number, got {v!r}")
            v = float(v)
        elif isinstance(d, str) and not isinstance(v, str):
            raise TypeError(f"parameter {name} must be a string, got {v!r}")
        elif isinstance(d, list):
            try:
                v = [float(x) for x in v]
            except (TypeError, ValueError):
                raise TypeError(f"parameter {name} must be a list of numbers, got {v!r}") from None
            if len(v) != len(d):
                raise ValueError(f"parameter {name} must have {len(d)} numbers, got {len(v)}")
        if spec.min is not None and v < spec.min or spec.max is not None and v > spec.max:
            raise ValueError(f"parameter {name}={v!r} outside [{spec.min}, {spec.max}]")
        if spec.choices is not None and v not in spec.choices:
            raise ValueError(f"parameter {name}={v!r} not one of {list(spec.choices)}")
        out[name] = v
    if specs is None:
        check_memory_fits(out)
    return out


def check_memory_fits(p: dict[str, Any], ram_bytes: int | None = None) -> None:
    """ValueError naming the size when the training memory's relation matrix (int8, capacity x
    capacity: :class:`airloop_core.memory.MemoryBuffer`) would exceed ``training.memory_max_ram_share``
    of the RAM (``ram_bytes``, default this machine's): refused at start rather than killed later."""
    if not p["training.enabled"]:
        return
    import os

    ram = ram_bytes if ram_bytes is not None else os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    need = int(p["training.memory_capacity"]) ** 2
    if need > p["training.memory_max_ram_share"] * ram:
        raise ValueError(f"parameter training.memory_capacity={p['training.memory_capacity']} needs a "
                         f"{need / 2**30:.1f} GiB relation matrix, more than training.memory_max_ram_share="
                         f"{p['training.memory_max_ram_share']} of this machine's {ram / 2**30:.1f} GiB RAM")


def read_params_file(path) -> dict[str, Any]:
    """The node's parameters with a ROS parameter file's ``/**`` values over the defaults (flat dotted
    names; a preset such as ``config/synthetic.yaml``). Keys rclpy declares itself (``use_sim_time``)
    are left out; the rest is not validated here (:func:`validate` does)."""
    from pathlib import Path

    import yaml

    doc = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a ROS parameter file (a mapping at the top)")
    out = dict(defaults())

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                flat(v, f"{prefix}{k}.")
            elif f"{prefix}{k}" != "use_sim_time":
                out[f"{prefix}{k}"] = v
    flat(((doc.get("/**") or {}).get("ros__parameters")) or {})
    return out

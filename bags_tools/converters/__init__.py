"""Data-set converters: one module per data set, each ``iter_records(path, **opts)``
(-> FrameRecords) and ``add_parser(subparsers)`` (-> ``airloop-bags convert <name>``)."""

from __future__ import annotations

import importlib

# Module names under bags_tools.converters, in the order `convert --help` lists them.
CONVERTERS = ("nordland", "robotcar", "tartanair", "folder", "ros1", "multi")


def get(name: str):
    """The converter module called ``name`` (KeyError naming the choices otherwise)."""
    if name not in CONVERTERS:
        raise KeyError(f"unknown data set {name!r}; choose from {list(CONVERTERS)}")
    return importlib.import_module(f"bags_tools.converters.{name}")


def add_parsers(subparsers) -> None:
    for name in CONVERTERS:
        get(name).add_parser(subparsers)

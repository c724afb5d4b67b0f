"""The machinery behind the typed sections: a parameter table mapped onto one dataclass per prefix.

A :class:`Config` subclass (the node's :class:`~airloop_ros.settings.sections.NodeConfig`, the
backend's :class:`~airloop_ros.settings.backend.BackendConfig`) has one attribute per section, each
a :class:`Section` dataclass whose fields carry types only: defaults, ranges and descriptions stay in
the table. A name maps by rule: ``a.b`` -> section ``a`` field ``b``, ``a.b.c`` -> section ``a``
field ``b_c``; the table's undotted names (``state_path``, ``torch_threads``) by the config's
``UNDOTTED``, so the names users set never change. :func:`bind` checks at import that the table
and the fields map one to one.

Sections are plain mutable dataclasses, shared by reference: the parts of the node hold the
sections they read and read a field each time they use it, so a runtime change
(:meth:`Config.set`, from the node's parameter callback) reaches them at their next read.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from typing import Any, ClassVar

from airloop_ros.settings.spec import ParamSpec

__all__ = ["Config", "Section", "bind"]


def _copy(v):
    return list(v) if isinstance(v, list) else v


class Section:
    """Base of the section dataclasses. ``NAMES``: field -> parameter name (set by :func:`bind`)."""

    __slots__ = ()
    NAMES: ClassVar[dict[str, str]] = {}

    @classmethod
    def from_params(cls, p: Mapping[str, Any]):
        """This section from a flat dict holding (at least) its parameters."""
        return cls(**{f: _copy(p[name]) for f, name in cls.NAMES.items()})

    def to_params(self) -> dict[str, Any]:
        return {name: _copy(getattr(self, f)) for f, name in self.NAMES.items()}


class Config:
    """One attribute per section (see module docstring). Subclasses are dataclasses naming
    ``TABLE`` (their parameter table) and ``UNDOTTED`` (undotted name -> (section, field))."""

    TABLE: ClassVar[tuple[ParamSpec, ...]] = ()
    UNDOTTED: ClassVar[dict[str, tuple[str, str]]] = {}

    @classmethod
    def place(cls, name: str) -> tuple[str, str]:
        """(section, field) of the parameter ``name``."""
        if name in cls.UNDOTTED:
            return cls.UNDOTTED[name]
        section, dot, rest = name.partition(".")
        if not dot:
            raise KeyError(f"parameter {name!r} has no section (add it to {cls.__name__}.UNDOTTED)")
        return section, rest.replace(".", "_")

    @classmethod
    def section_types(cls) -> dict[str, type[Section]]:
        """section attribute -> its dataclass, in declaration order."""
        hints = typing.get_type_hints(cls)
        return {f.name: hints[f.name] for f in dataclasses.fields(cls)}

    @classmethod
    def from_params(cls, p: Mapping[str, Any]):
        """Built once from validated parameters (every entry of the table; KeyError names the missing
        or unknown one)."""
        unknown = [k for k in p if k not in cls._names()]
        if unknown:
            raise KeyError(f"unknown parameter {unknown[0]!r}")
        return cls(**{s: t.from_params(p) for s, t in cls.section_types().items()})

    @classmethod
    def _names(cls) -> frozenset[str]:
        return frozenset(spec.name for spec in cls.TABLE)

    def to_params(self) -> dict[str, Any]:
        """The flat dict again (table order): for what needs the flat form (the learner process, the
        state file's config check through older entry points, benches)."""
        out = {}
        for spec in self.TABLE:
            section, field = self.place(spec.name)
            out[spec.name] = _copy(getattr(getattr(self, section), field))
        return out

    def get(self, name: str) -> Any:
        section, field = self.place(name)
        return getattr(getattr(self, section), field)

    def set(self, name: str, value: Any) -> None:
        """Set one parameter on the section object the parts hold (a validated value: the caller's job)."""
        section, field = self.place(name)
        if name not in self._names():
            raise KeyError(f"unknown parameter {name!r}")
        setattr(getattr(self, section), field, _copy(value))


def bind(config: type[Config]) -> type[Config]:
    """Fill each section's ``NAMES`` from ``config``'s table; TypeError unless every table entry maps to
    exactly one field and every field to one entry."""
    types = config.section_types()
    names: dict[str, dict[str, str]] = {s: {} for s in types}
    for spec in config.TABLE:
        section, field = config.place(spec.name)
        if section not in types:
            raise TypeError(f"{config.__name__}: parameter {spec.name} names no section {section!r}")
        fields = {f.name for f in dataclasses.fields(types[section])}
        if field not in fields or field in names[section]:
            raise TypeError(f"{config.__name__}: parameter {spec.name} maps to {section}.{field}, which "
                            f"{'is taken' if field in names[section] else 'is no field'}")
        names[section][field] = spec.name
    for section, t in types.items():
        missing = [f.name for f in dataclasses.fields(t) if f.name not in names[section]]
        if missing:
            raise TypeError(f"{config.__name__}: {t.__name__} fields without a parameter: {missing}")
        if t.NAMES and t.NAMES != names[section]:
            raise TypeError(f"{t.__name__} is bound to another table")
        order = [f.name for f in dataclasses.fields(t)]
        t.NAMES = {f: names[section][f] for f in order}
    return config

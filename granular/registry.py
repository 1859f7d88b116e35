"""Name -> class registries filled through package entry points.

Modelled on Gymnasium's env registry and xarray's backend plugins: each
registry is bound to one entry-point group (``granular.drivers``,
``granular.loading``, ``granular.analysers``). Built-ins are declared in our own
``pyproject.toml`` and found exactly like a third party's plugin. Discovery is
lazy and cached; a plugin that fails to import becomes a warning, not a crash.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from importlib import metadata
from typing import Any, Generic, TypeVar

from granular.errors import InputError

T = TypeVar("T")


class Registry(Generic[T]):
    """Lazily discovered mapping from names to classes of one kind."""

    def __init__(self, group: str, kind: str):
        self.group = group
        self.kind = kind
        self._entries: dict[str, type[T]] = {}
        self._discovered = False

    def _discover(self) -> None:
        if self._discovered:
            return
        self._discovered = True
        for ep in metadata.entry_points(group=self.group):
            if ep.name in self._entries:
                continue
            try:
                self._entries[ep.name] = ep.load()
            except Exception as exc:  # a broken plugin must not break granular
                warnings.warn(f"{self.kind} plugin {ep.name!r} ({ep.value}) failed to load: "
                              f"{type(exc).__name__}: {exc}", RuntimeWarning, stacklevel=3)

    def register(self, name: str, cls: type[T], *, replace: bool = False) -> type[T]:
        """Add ``cls`` under ``name`` (tests and interactive use; plugins use entry points)."""
        self._discover()
        if name in self._entries and not replace and self._entries[name] is not cls:
            raise InputError(f"{self.kind} {name!r} is already registered")
        self._entries[name] = cls
        return cls

    def unregister(self, name: str) -> None:
        """Remove ``name`` (no error if absent)."""
        self._entries.pop(name, None)

    def get(self, name_or_cls: str | type[T]) -> type[T]:
        """The class registered as ``name``; a class passed in is returned as is."""
        if isinstance(name_or_cls, type):
            return name_or_cls
        self._discover()
        try:
            return self._entries[name_or_cls]
        except KeyError:
            raise InputError(f"unknown {self.kind} {name_or_cls!r}; available: "
                             f"{', '.join(self.available()) or 'none'}") from None

    def available(self) -> list[str]:
        """Sorted names of every registered class."""
        self._discover()
        return sorted(self._entries)

    def names(self) -> list[str]:
        """Sorted names registered or declared as entry points, without importing any
        plugin (for help texts: a broken plugin is still listed)."""
        declared = {ep.name for ep in metadata.entry_points(group=self.group)}
        return sorted(declared | set(self._entries))

    def __contains__(self, name: object) -> bool:
        self._discover()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.available())


def parse_spec(spec: str, what: str = "driver") -> tuple[str, str, dict[str, Any]]:
    """``name[:key=value[:key=value...]]`` -> (label, name, options); values JSON if they parse.

    Example: ``md:damping=0.1:relax="damped"`` or ``md:damping=0.1:relax=damped``.
    ``what`` names the kind of spec in the messages (analyser specs share the syntax).
    """
    parts = spec.strip().split(":")
    name = parts[0]
    if not name:
        raise InputError(f"{what} spec {spec!r} has no {what} name")
    options = dict(parse_option(item, f"{what} spec {spec!r}: expected key=value, got {item!r}")
                   for item in parts[1:])
    return spec.strip(), name, options


def parse_option(item: str, complaint: str) -> tuple[str, Any]:
    """``key=value`` -> (key, value), the value JSON when it parses, else the text.

    InputError(``complaint``) when ``item`` has no ``=`` or no key.
    """
    key, sep, text = item.partition("=")
    if not sep or not key:
        raise InputError(complaint)
    try:
        return key, json.loads(text)
    except json.JSONDecodeError:
        return key, text

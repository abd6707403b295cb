"""Command-line flags from config dataclasses: each flag is declared once, on the field it sets.

A field's ``metadata=flag(...)`` holds its flag names and argparse settings; fields without one
get ``--field-name`` with a type taken from their default (int, float, str; a ``False`` bool is
a switch). :func:`add_arguments` puts a dataclass's fields on a parser, :func:`from_args` builds
the dataclass back from the parsed namespace, so the config and its command line cannot drift
apart. Imports nothing from the package (any part may use it).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Collection
from typing import Any, TypeVar

T = TypeVar("T")
_KEY = "jnd_patch.cli"


def flag(*names: str, help: str = "", convert: Callable[[Any], Any] | None = None, hidden: bool = False,
         **argparse_kwargs: Any) -> dict[str, Any]:
    """Field metadata: flag ``names`` (default ``--field-name``), argparse settings, and ``convert``
    (parsed value -> field value, e.g. ``tuple``). ``hidden``: the field has no flag."""
    return {_KEY: {"names": names, "help": help, "convert": convert, "hidden": hidden, **argparse_kwargs}}


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _exposed(cls: type, only: Collection[str] | None, skip: Collection[str]) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if (only is None or f.name in only) and f.name not in skip
            and not f.metadata.get(_KEY, {}).get("hidden", False)]


def add_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *,
                  only: Collection[str] | None = None, skip: Collection[str] = (), unset: bool = False) -> None:
    """One flag per field of ``cls`` (``only`` / ``skip`` select fields). ``unset``: every flag defaults
    to None, so the caller can tell a flag given from one left out (e.g. to keep a checkpoint's value)."""
    for f in _exposed(cls, only, skip):
        spec = {k: v for k, v in f.metadata.get(_KEY, {}).items() if k not in ("convert", "hidden")}
        names = spec.pop("names", ()) or (f"--{f.name.replace('_', '-')}",)
        default = _default(f)
        if "type" not in spec and "action" not in spec and "nargs" not in spec:
            if isinstance(default, bool):
                if default:
                    raise TypeError(f"{cls.__name__}.{f.name}: a bool defaulting to True needs flag(action=...)")
                spec["action"] = "store_true"
            elif isinstance(default, (int, float, str)):
                spec["type"] = type(default)
        spec.setdefault("default", None if unset else default)
        if unset and default is not None and spec.get("help") and "default" not in spec["help"]:
            spec["help"] += f" (default {default})"
        parser.add_argument(*names, dest=f.name, **spec)


def from_args(cls: type[T], args: argparse.Namespace, *, only: Collection[str] | None = None,
              skip: Collection[str] = (), **overrides: Any) -> T:
    """``cls`` from the flags :func:`add_arguments` put on the parser; ``overrides`` set other fields."""
    kwargs = {}
    for f in _exposed(cls, only, skip):
        if f.name in overrides:
            continue
        value = getattr(args, f.name)
        convert = f.metadata.get(_KEY, {}).get("convert")
        kwargs[f.name] = convert(value) if convert is not None else value
    return cls(**kwargs, **overrides)


def given(cls: type, args: argparse.Namespace, *, only: Collection[str] | None = None,
          skip: Collection[str] = ()) -> dict[str, Any]:
    """The fields of ``cls`` whose flags were given (added with ``unset=True``), converted."""
    out = {}
    for f in _exposed(cls, only, skip):
        value = getattr(args, f.name)
        if value is not None:
            convert = f.metadata.get(_KEY, {}).get("convert")
            out[f.name] = convert(value) if convert is not None else value
    return out


__all__ = ["add_arguments", "flag", "from_args", "given"]

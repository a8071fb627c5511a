"""Command-line options declared once, as dataclass fields.

A command's options are the fields of a dataclass; each field's ``metadata`` holds what argparse needs
beyond the type and the default::

    @dataclass
    class Options:
        history: int = option(20, "history length H, steps", minimum=1)
        encoder: str = option("tcn", "encoder type", choices=ENCODERS)

:func:`add_arguments` turns the fields into ``--kebab-case`` flags (a ``bool`` becomes a ``store_true``
flag, a required field a required flag), appending ``(default X)`` to the help; :func:`from_args` builds the
dataclass back from the parsed namespace and checks ``minimum``, raising
:class:`~lhdyn_ros.errors.UsageError`. The default is written in the dataclass only.
"""
from __future__ import annotations

import argparse
import dataclasses
import typing

from .errors import UsageError

#: a field without a default value must be given on the command line
REQUIRED = dataclasses.MISSING


def option(default=REQUIRED, help: str = "", *, choices=None, metavar=None, minimum=None,
           default_text: str | None = None):
    """A dataclass field that is also a command-line option.

    ``minimum``: the smallest accepted value (checked by :func:`from_args`); ``default_text``: how the
    help states the default when the value itself does not say it (e.g. ``None`` meaning "automatic").
    """
    meta = {"help": help, "choices": choices, "metavar": metavar, "minimum": minimum,
            "default_text": default_text}
    if default is REQUIRED:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def flag(name: str) -> str:
    """``eval_every`` -> ``--eval-every``."""
    return "--" + name.replace("_", "-")


def _base_type(hint):
    """``int | None`` -> ``int``."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args else hint


def add_arguments(parser: argparse.ArgumentParser, cls) -> None:
    """One ``--flag`` per field of dataclass ``cls`` (see the module doc)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        kind = _base_type(hints[f.name])
        required = f.default is REQUIRED and f.default_factory is REQUIRED
        text = meta.get("help", "").replace("%", "%%")  # argparse formats help with %
        if kind is bool:
            parser.add_argument(flag(f.name), action="store_true", default=bool(f.default), help=text)
            continue
        if not required:
            shown = meta.get("default_text")
            if shown is None:
                shown = f"{f.default:g}" if isinstance(f.default, float) else f.default
            text = f"{text} (default {str(shown).replace('%', '%%')})"
        kwargs = {"type": kind, "help": text, "required": required}
        if not required:
            kwargs["default"] = f.default
        if meta.get("choices"):
            kwargs["choices"] = tuple(meta["choices"])
        if meta.get("metavar"):
            kwargs["metavar"] = meta["metavar"]
        parser.add_argument(flag(f.name), **kwargs)


def from_args(cls, args: argparse.Namespace):
    """The dataclass ``cls`` filled from parsed ``args``; :class:`UsageError` for a value below its minimum."""
    values = {}
    for f in dataclasses.fields(cls):
        value = getattr(args, f.name)
        low = f.metadata.get("minimum")
        if low is not None and value is not None and value < low:
            raise UsageError(f"must be >= {low}, got {value}", flag(f.name))
        values[f.name] = value
    return cls(**values)

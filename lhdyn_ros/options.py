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


def parse_list(text: str) -> tuple:
    """``"v, q,w"`` -> ``("v", "q", "w")`` (the command-line form of a ``tuple`` option)."""
    return tuple(c.strip() for c in str(text).split(",") if c.strip())


def shown(value) -> str:
    """How a value reads on the command line: ``1e-3`` -> ``0.001``, ``("v", "q")`` -> ``v,q``."""
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def _nested(kind) -> bool:
    """``kind`` is a dataclass (a field of that type holds options of its own)."""
    return isinstance(kind, type) and dataclasses.is_dataclass(kind)


def _fields(cls):
    """``(field, base type)`` of ``cls``'s options: fields declared with :func:`option`, and nested
    dataclass fields (whose options are flags of their own, without a prefix)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = _base_type(hints[f.name])
        if "help" in f.metadata or _nested(kind):
            yield f, kind


def names(cls) -> list[str]:
    """The option names of ``cls`` (nested dataclasses' included), as they are flags: ``--NAME``."""
    return [n for f, kind in _fields(cls) for n in (names(kind) if _nested(kind) else [f.name])]


def add_arguments(parser: argparse.ArgumentParser, cls) -> None:
    """One ``--flag`` per option of dataclass ``cls`` (see the module doc)."""
    for f, kind in _fields(cls):
        if _nested(kind):
            add_arguments(parser, kind)
            continue
        meta = f.metadata
        required = f.default is REQUIRED and f.default_factory is REQUIRED
        text = meta.get("help", "").replace("%", "%%")  # argparse formats help with %
        if kind is bool:
            parser.add_argument(flag(f.name), action="store_true", default=bool(f.default), help=text)
            continue
        if not required:
            default = meta.get("default_text")
            default = shown(f.default) if default is None else default
            text = f"{text} (default {default.replace('%', '%%')})"
        kwargs = {"type": parse_list if kind is tuple else kind, "help": text, "required": required}
        if not required:
            kwargs["default"] = f.default
        if meta.get("choices"):
            kwargs["choices"] = tuple(meta["choices"])
        if meta.get("metavar"):
            kwargs["metavar"] = meta["metavar"]
        parser.add_argument(flag(f.name), **kwargs)


def _check_minimum(f, value) -> None:
    low = f.metadata.get("minimum")
    if low is not None and value is not None and value < low:
        raise UsageError(f"must be >= {low}, got {value}", flag(f.name))


def check(obj) -> None:
    """:class:`UsageError` naming the flag of an option of ``obj`` below its ``minimum``."""
    for f, kind in _fields(type(obj)):
        if _nested(kind):
            check(getattr(obj, f.name))
        else:
            _check_minimum(f, getattr(obj, f.name))


def build(cls, values: dict):
    """``cls`` from option values by name (``values`` may be an ``argparse.Namespace``'s ``vars``; nested
    dataclasses take theirs from the same mapping, a ``tuple`` option also a comma list); options not given
    keep their defaults. :class:`UsageError` for an option below its minimum or options that do not go
    together (a ``ValueError`` of the dataclass's own checks)."""
    kwargs = {}
    for f, kind in _fields(cls):
        if _nested(kind):
            kwargs[f.name] = build(kind, values)
        elif f.name in values:
            value = values[f.name]
            kwargs[f.name] = parse_list(value) if kind is tuple and isinstance(value, str) else value
    plain = {f.name for f in dataclasses.fields(cls)} - {f.name for f, _ in _fields(cls)}
    kwargs.update({k: values[k] for k in plain if k in values})
    for f, kind in _fields(cls):
        if not _nested(kind):
            _check_minimum(f, kwargs.get(f.name))
    try:
        return cls(**kwargs)
    except ValueError as exc:  # the dataclass's own check of options that do not go together
        raise UsageError(str(exc), "options", hint="see --help") from exc


def from_args(cls, args: argparse.Namespace):
    """The dataclass ``cls`` filled from parsed ``args`` (:func:`build`)."""
    return build(cls, vars(args))


def values(obj) -> dict:
    """``{name: value}`` of the options of dataclass ``obj`` (a nested dataclass's under its own names)."""
    out = {}
    for f, kind in _fields(type(obj)):
        value = getattr(obj, f.name)
        if _nested(kind):
            out.update(values(value))
        else:
            out[f.name] = value
    return out

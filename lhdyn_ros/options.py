"""Command-line options declared once, as dataclass fields.

A command's options are the fields of a dataclass; each field's ``metadata`` holds what argparse needs
beyond the type and the default::

    @dataclass
    class Options:
        history: int = option(20, "history length H, steps", minimum=1)
        encoder: str = option("tcn", "encoder type", choices=ENCODERS)

:func:`add_arguments` turns the fields into ``--kebab-case`` flags (a ``bool`` becomes a ``store_true``
flag, or ``--x`` / ``--no-x`` when its default is True; a required field a required flag), appending
``(default X)`` to the help; :func:`from_args` builds the dataclass back from the parsed namespace and checks
``minimum``, raising :class:`~lhdyn_ros.errors.UsageError`. The default is written in the dataclass only.

Recipes: a dataclass may name sets of option values chosen by one of its options (``RECIPES =
Recipes("parametrisation", {"bundled": {...}, "paper": {}}, default="bundled")``). An option a recipe names
takes the chosen recipe's value unless it is given itself, else its field default; its flag's help lists the
value under each recipe, a ``bool`` of theirs is ``--x`` / ``--no-x``. :func:`build` applies the recipe and
records its name in the choosing option; a dataclass constructed directly holds the values it was given and
the field defaults (its choosing option then ``None``: no recipe applied).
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


@dataclasses.dataclass(frozen=True)
class Recipes:
    """Named sets of option values, one chosen by the option ``chooser`` (see the module doc).

    ``table``: recipe name -> ``{option name: value}``; an option no recipe names keeps its field default
    under every recipe, one that some recipes name takes its field default under the others.
    ``default``: the recipe applied when ``chooser`` is not given.
    """

    chooser: str
    table: dict
    default: str

    def __post_init__(self):
        if self.default not in self.table:
            raise ValueError(f"default recipe {self.default!r} is not one of {sorted(self.table)}")

    @property
    def names(self) -> list:
        """The options some recipe sets, in the order the recipes name them."""
        return list(dict.fromkeys(n for r in self.table.values() for n in r))

    def value(self, recipe: str, f) -> object:
        """Option ``f``'s (a dataclass field) value under ``recipe``."""
        return self.table[recipe].get(f.name, f.default)

    def help(self, f) -> str:
        """``(default body; --parametrisation paper: world)``: the option's value under each recipe."""
        def text(v):
            return ("on" if v else "off") if isinstance(v, bool) else shown(v)
        others = [f"{flag(self.chooser)} {r}: {text(self.value(r, f))}" for r in self.table if r != self.default]
        return f"(default {'; '.join([text(self.value(self.default, f)), *others])})"

    def apply(self, values: dict) -> dict:
        """``values`` with the chosen recipe's values under those given (a recipe option given as ``None``
        is not given: that is how the parser says so) and the chooser set to the recipe's name."""
        given = {k: v for k, v in values.items() if not (v is None and (k in self.names or k == self.chooser))}
        name = given.get(self.chooser, self.default)
        if name not in self.table:
            raise UsageError(f"unknown {self.chooser} {name!r}", flag(self.chooser),
                             hint=f"one of {', '.join(self.table)}")
        return {**self.table[name], **given, self.chooser: name}


def recipes_of(cls) -> Recipes | None:
    """The :class:`Recipes` a dataclass declares (its ``RECIPES`` attribute), or None."""
    found = getattr(cls, "RECIPES", None)
    return found if isinstance(found, Recipes) else None


def add_arguments(parser: argparse.ArgumentParser, cls, recipes: Recipes | None = None) -> None:
    """One ``--flag`` per option of dataclass ``cls`` (see the module doc); ``recipes``: those of an
    enclosing dataclass (nested dataclasses' options are flags of the same parser)."""
    recipes = recipes_of(cls) or recipes
    for f, kind in _fields(cls):
        if _nested(kind):
            add_arguments(parser, kind, recipes)
            continue
        meta = f.metadata
        required = f.default is REQUIRED and f.default_factory is REQUIRED
        text = meta.get("help", "").replace("%", "%%")  # argparse formats help with %
        by_recipe = recipes is not None and f.name in recipes.names
        if by_recipe:  # None: not given, the recipe's value (Recipes.apply)
            text = f"{text} {recipes.help(f)}".replace("%", "%%")
            if kind is bool:
                parser.add_argument(flag(f.name), action=argparse.BooleanOptionalAction, default=None, help=text)
                continue
        elif kind is bool:  # on by default: --x / --no-x; else a store_true --x
            action = argparse.BooleanOptionalAction if f.default is True else "store_true"
            parser.add_argument(flag(f.name), action=action, default=bool(f.default), help=text)
            continue
        chooser = recipes is not None and f.name == recipes.chooser
        if not required and not by_recipe:
            default = recipes.default if chooser else meta.get("default_text")
            default = shown(f.default) if default is None else default
            text = f"{text} (default {default.replace('%', '%%')})"
        kwargs = {"type": parse_list if kind is tuple else kind, "help": text, "required": required}
        if not required:
            kwargs["default"] = None if by_recipe or chooser else f.default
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
    keep their defaults; a dataclass with :class:`Recipes` takes the chosen recipe's values first
    (:meth:`Recipes.apply`). :class:`UsageError` for an option below its minimum or options that do not go
    together (a ``ValueError`` of the dataclass's own checks, the recipe named when one applied)."""
    recipes = recipes_of(cls)
    if recipes is not None:
        values = recipes.apply(dict(values))
    try:
        return _construct(cls, values)
    except ValueError as exc:  # the dataclass's own check of options that do not go together
        hint = "see --help" if recipes is None else recipe_hint(recipes, values[recipes.chooser])
        raise UsageError(str(exc), "options", hint=hint) from exc


def _construct(cls, values: dict):
    """:func:`build` without the recipe and the error wrapping (``ValueError`` passes through)."""
    kwargs = {}
    for f, kind in _fields(cls):
        if _nested(kind):
            kwargs[f.name] = _construct(kind, values)
        elif f.name in values:
            value = values[f.name]
            kwargs[f.name] = parse_list(value) if kind is tuple and isinstance(value, str) else value
    plain = {f.name for f in dataclasses.fields(cls)} - {f.name for f, _ in _fields(cls)}
    kwargs.update({k: values[k] for k in plain if k in values})
    for f, kind in _fields(cls):
        if not _nested(kind):
            _check_minimum(f, kwargs.get(f.name))
    return cls(**kwargs)


def as_flags(values: dict) -> list:
    """Option values as command-line words: ``{"observer": True, "loss": "log"}`` -> ``["--observer",
    "--loss", "log"]`` (``False`` -> ``--no-NAME``, the form of a recipe's ``bool`` option)."""
    out = []
    for k, v in values.items():
        if isinstance(v, bool):
            out.append(flag(k) if v else "--no-" + k.replace("_", "-"))
        else:
            out += [flag(k), shown(v)]
    return out


def recipe_hint(recipes: Recipes, name: str) -> str:
    """What to do when a recipe's options and given ones do not go together."""
    set_ = " ".join(as_flags(recipes.table[name]))
    others = ", ".join(r for r in recipes.table if r != name)
    return (f"{flag(recipes.chooser)} {name} sets {set_ or 'nothing'}: override the one in the way, or use "
            f"{flag(recipes.chooser)} {others}")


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

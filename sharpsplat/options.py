"""Command-line options generated from config dataclasses, so each default is written once.

A config field becomes a flag when it is declared with :func:`option`, which stores the help
text and the value's limits in the field's metadata. :func:`add_options` turns such fields into
argparse flags (default ``None``, so a caller can tell what the user set, e.g. on --resume);
:func:`apply_options` copies the flags the user gave into a config with ``dataclasses.replace``,
so the config's ``__post_init__`` -- where :func:`check_fields` validates every value -- runs
again. The help shows the config's own default. Nerfstudio's tyro configs and Inria's
``ParamGroup`` do the same job; this is the small part of it we need, on plain argparse.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

_META = "sharpsplat"


def option(
    default: Any,
    help: str,
    *,
    flag: str | None = None,
    aliases: Sequence[str] = (),
    metavar: str | None = None,
    choices: Sequence[Any] | None = None,
    parse: Callable[[str], Any] | None = None,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    cli: bool = True,
) -> Any:
    """A dataclass field with a default and what the CLI and the validation need to know.

    Args:
        default: the one default of this quantity.
        help: one line for --help (the default is appended).
        flag: the flag without dashes (default: the field name with - for _).
        aliases: older flag names still accepted (hidden from --help).
        metavar, choices: as argparse's.
        parse: text -> value, for values that are not a plain int / float / str.
        ge, gt, le: limits every value must meet (checked by :func:`check_fields`).
        cli: False for a validated field that has no flag.
    """
    meta = {
        "help": help,
        "flag": flag,
        "aliases": tuple(aliases),
        "metavar": metavar,
        "choices": None if choices is None else tuple(choices),
        "parse": parse,
        "ge": ge,
        "gt": gt,
        "le": le,
        "cli": cli,
    }
    if isinstance(default, (list, dict, set)):
        raise TypeError("use an immutable default (a tuple) for option fields")
    return dataclasses.field(default=default, metadata={_META: meta})


class Validated:
    """Dataclass mix-in: every option field is checked at construction (and on replace)."""

    def __post_init__(self) -> None:
        check_fields(self)

    def __setattr__(self, name: str, value: Any) -> None:
        # A misspelt key (cfg.densify.densify_start for start_iter) would otherwise be a new
        # attribute that nothing reads: the setting silently not applied.
        if name not in getattr(self, "__dataclass_fields__", {name: None}):
            raise AttributeError(f"{type(self).__name__} has no option {name!r}")
        object.__setattr__(self, name, value)


def _meta(f: dataclasses.Field) -> dict[str, Any] | None:
    return f.metadata.get(_META)


def _describe(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(_describe(v) for v in value) if value else "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None:
        return "none"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def check_fields(obj: Any) -> None:
    """Raise ValueError naming the field when a value breaks its option's limits.

    Floats must be finite (a NaN weight would silently switch a term off, and NaN is not JSON);
    ints must be ints (not bools); ``choices`` and ``ge`` / ``gt`` / ``le`` are enforced; tuples
    are checked element by element. ``None`` passes (an unset optional value).
    """
    name = type(obj).__name__
    for f in dataclasses.fields(obj):
        meta = _meta(f)
        if meta is None:
            continue
        value = getattr(obj, f.name)
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if v is None:
                continue
            where = f"{name}.{f.name}"
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{where} must be a finite number, got {v}")
            if isinstance(f.default, bool) and not isinstance(v, bool):
                raise ValueError(f"{where} must be true or false, got {v!r}")
            if meta["choices"] is not None and v not in meta["choices"]:
                allowed = ", ".join(map(str, meta["choices"]))
                raise ValueError(f"{where} must be one of {allowed}, got {v!r}")
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if meta["ge"] is not None and not v >= meta["ge"]:
                    raise ValueError(f"{where} must be >= {meta['ge']:g}, got {v:g}")
                if meta["gt"] is not None and not v > meta["gt"]:
                    raise ValueError(f"{where} must be > {meta['gt']:g}, got {v:g}")
                if meta["le"] is not None and not v <= meta["le"]:
                    raise ValueError(f"{where} must be <= {meta['le']:g}, got {v:g}")


def _parser_for(f: dataclasses.Field, meta: dict[str, Any]) -> Callable[[str], Any] | None:
    if meta["parse"] is not None:
        return _argparse_type(meta["parse"])
    default = f.default
    if isinstance(default, bool):
        return None
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return _argparse_type(finite_float)
    return str


def _metavar(default: Any, meta: dict[str, Any]) -> str:
    if meta["parse"] is int or isinstance(default, int):
        return "N"
    if isinstance(default, float):
        return "X"
    return "LIST" if isinstance(default, tuple) else "VALUE"


def finite_float(text: str) -> float:
    """float() that refuses nan and inf (a NaN weight would silently switch a term off)."""
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"want a finite number, got {text!r}")
    return v


def _argparse_type(fn: Callable[[str], Any]) -> Callable[[str], Any]:
    """``fn`` with its ValueError shown by argparse as a one-line usage error."""

    def parse(text: str) -> Any:
        try:
            return fn(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = getattr(fn, "__name__", "value")
    return parse


def option_fields(cls: type) -> list[tuple[dataclasses.Field, dict[str, Any]]]:
    """The fields of ``cls`` that are command-line options, in declaration order."""
    out = []
    for f in dataclasses.fields(cls):
        meta = _meta(f)
        if meta is not None and meta["cli"]:
            out.append((f, meta))
    return out


def flag_of(f: dataclasses.Field, meta: dict[str, Any], prefix: str = "") -> str:
    return "--" + (meta["flag"] or prefix + f.name.replace("_", "-"))


def add_options(
    parser: argparse.ArgumentParser | Any,
    cls: type,
    *,
    dest_prefix: str = "",
    flag_prefix: str = "",
    skip: Sequence[str] = (),
) -> None:
    """Add a flag for every :func:`option` field of ``cls`` (default None = not given).

    ``dest_prefix`` keeps the destinations of nested configs apart ("loss." + "lambda_edge");
    ``flag_prefix`` is put before flags that do not name their own.
    """
    for f, meta in option_fields(cls):
        if f.name in skip:
            continue
        flag = flag_of(f, meta, flag_prefix)
        dest = dest_prefix + f.name
        help_text = f"{meta['help']} (default {_describe(f.default)})"
        kwargs: dict[str, Any] = {"dest": dest, "default": None, "help": help_text}
        if isinstance(f.default, bool):
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            kwargs["type"] = _parser_for(f, meta)
            kwargs["metavar"] = meta["metavar"] or _metavar(f.default, meta)
            if meta["choices"] is not None and meta["parse"] is None:
                kwargs["choices"] = meta["choices"]
                kwargs.pop("metavar")
        parser.add_argument(flag, **kwargs)
        for alias in meta["aliases"]:
            hidden = {**kwargs, "help": argparse.SUPPRESS}
            if "action" in hidden:  # an alias is a plain switch, not --x / --no-x
                hidden["action"] = "store_const"
                hidden["const"] = True
            parser.add_argument("--" + alias, **hidden)


def given_options(args: argparse.Namespace, cls: type, *, dest_prefix: str = "") -> dict:
    """{field name: value} for the options of ``cls`` the user gave (not None)."""
    out = {}
    for f, _ in option_fields(cls):
        value = getattr(args, dest_prefix + f.name, None)
        if value is not None:
            out[f.name] = value
    return out


def apply_options(obj: Any, args: argparse.Namespace, *, dest_prefix: str = "") -> Any:
    """A copy of ``obj`` with the options the user gave; nested configs follow their field name
    (``loss.lambda_edge``). Validation runs again on every config that changed."""
    changes = given_options(args, type(obj), dest_prefix=dest_prefix)
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            new = apply_options(value, args, dest_prefix=f"{dest_prefix}{f.name}.")
            if new is not value:
                changes[f.name] = new
    return dataclasses.replace(obj, **changes) if changes else obj


def with_values(obj: Any, values: dict[str, Any]) -> Any:
    """A copy of ``obj`` with dotted keys set ("densify.max_gaussians": 5000), validated.

    Lists are taken as tuples where the field is a tuple. Unknown keys are a ValueError.
    """
    own: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in values.items():
        head, _, rest = key.partition(".")
        if head not in names:
            raise ValueError(f"unknown {type(obj).__name__} setting {key!r}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            current = getattr(obj, head)
            if dataclasses.is_dataclass(current):
                raise ValueError(f"{key!r} is a group of settings; set its fields ({key}.NAME)")
            if isinstance(current, tuple) and isinstance(value, list):
                value = tuple(value)
            own[head] = value
    for head, sub in nested.items():
        current = getattr(obj, head)
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"{type(obj).__name__}.{head} has no fields to set")
        own[head] = with_values(current, sub)
    return dataclasses.replace(obj, **own) if own else obj


def parse_list(item: Callable[[str], Any], what: str) -> Callable[[str], tuple]:
    """A parser of comma-separated values: "0.001,0.01" -> (0.001, 0.01), order kept."""

    def parse(text: str) -> tuple:
        parts = [t.strip() for t in str(text).split(",") if t.strip()]
        if not parts:
            raise ValueError(f"want comma-separated {what}, got {text!r}")
        try:
            return tuple(item(t) for t in parts)
        except ValueError:
            raise ValueError(f"want comma-separated {what}, got {text!r}") from None

    parse.__name__ = what
    return parse

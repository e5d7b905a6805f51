"""Command-line flags derived from an options dataclass (the CleanRL/tyro style, by hand).

Each command declares one dataclass; every field is a flag (``carry_gru`` → ``--carry-gru``),
its docstring (the string literal right after the field) is the flag's help, its type and
default give the parser:

* ``bool`` with default ``False`` → a switch (``store_true``);
* ``Literal["a", "b"]`` → ``choices``;
* ``X | None`` → an optional ``X`` (``Path``, ``int``, ``float``, ``str``);
* ``list[X]`` → a repeatable flag (``action="append"``).

A field's ``metadata`` (see :func:`opt`) adjusts what the type cannot say: a parser for the
value (``positive_float``), a metavar, a positional argument, membership of a required
mutually exclusive group. :func:`parse` returns the dataclass instance, so a command reads
typed options, never an untyped namespace.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from collections.abc import Callable, Sequence
from functools import cache
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def opt(*, parse: Callable[[str], Any] | None = None,
        metavar: str | tuple[str, ...] | None = None,
        positional: bool = False, group: str | None = None, flag: str | None = None,
        nargs: str | None = None, const: Any = None,
        choices: Sequence[Any] | None = None) -> dict[str, Any]:
    """Field metadata for :func:`add_options`: ``field(default=..., metadata=opt(...))``.

    ``group`` names a required mutually exclusive group (exactly one of its flags is given);
    ``flag`` overrides the flag's name; ``nargs``/``const``/``choices`` as in argparse
    (``nargs="?"`` with ``const`` for a flag whose value is optional)."""
    return {"cli": {"parse": parse, "metavar": metavar, "positional": positional,
                    "group": group, "flag": flag, "nargs": nargs, "const": const,
                    "choices": None if choices is None else tuple(choices)}}


@cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` of a dataclass and its bases (the string after each field)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # no source (frozen app): flags without help
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, [*body[1:], None], strict=True):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _unwrap_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def _argument(f: dataclasses.Field[Any], tp: Any, help_text: str) -> tuple[list[str],
                                                                              dict[str, Any]]:
    meta = f.metadata.get("cli", {})
    default = None if f.default is dataclasses.MISSING else f.default
    if f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    kw: dict[str, Any] = {"help": help_text or None}
    if meta.get("positional"):
        names = [f.name]
    else:
        names = [meta.get("flag") or "--" + f.name.replace("_", "-")]
        kw["dest"] = f.name
        kw["default"] = default
    base = _unwrap_optional(tp)
    if base is bool:
        if default:
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["action"] = "store_true"
        return names, kw
    if typing.get_origin(base) is typing.Literal:
        kw["choices"] = typing.get_args(base)
    elif typing.get_origin(base) is list:
        kw["action"] = "append"
        (base,) = typing.get_args(base)
        kw["type"] = meta.get("parse") or base
    else:
        kw["type"] = meta.get("parse") or base
    for key in ("metavar", "nargs", "const", "choices"):
        if meta.get(key) is not None:
            kw[key] = meta[key]
    if default is not None and kw["help"] and not isinstance(default, bool):
        shown = default if not isinstance(default, Path) else str(default)
        kw["help"] += f" (default: {shown})"
    return names, kw


def add_options(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add one argument per field of the dataclass ``cls`` to ``parser``."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    groups: dict[str, Any] = {}
    own = cls.__dict__.get("__annotations__", {})
    ordered = sorted(dataclasses.fields(cls), key=lambda f: f.name not in own)  # own first
    for f in ordered:
        if not f.init:
            continue
        names, kw = _argument(f, hints[f.name], docs.get(f.name, ""))
        group = f.metadata.get("cli", {}).get("group")
        target: Any = parser
        if group is not None:
            if group not in groups:
                groups[group] = parser.add_mutually_exclusive_group(required=True)
            target = groups[group]
        target.add_argument(*names, **kw)


def from_namespace(cls: type[T], ns: argparse.Namespace) -> T:
    """The dataclass ``cls`` with the parsed values of its fields."""
    values = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls)  # type: ignore[arg-type]
              if f.init and hasattr(ns, f.name)}
    return cls(**values)


def parse(cls: type[T], parser: argparse.ArgumentParser, argv: Sequence[str]) -> T:
    """Parse ``argv`` with ``parser`` (built with :func:`add_options` for ``cls``)."""
    return from_namespace(cls, parser.parse_args(list(argv)))

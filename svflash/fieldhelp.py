"""Config fields in words: type, default, allowed values and ``help=`` text.

What ``svflash plugins KIND/NAME`` prints for a stage's ``Config`` and ``svflash run --help``
adds for the run config and the selected stages. The allowed values come from the same field
metadata that ``svflash.config.validate_fields`` checks (``choices``, ``range``, ``below``,
``item_choices``, ``positive``, ``length``, ``output``).
"""
from __future__ import annotations

import dataclasses
import textwrap
import typing
from dataclasses import dataclass
from typing import List, Sequence

__all__ = ["FieldDoc", "field_docs", "format_field_docs"]


@dataclass(frozen=True)
class FieldDoc:
    """One config key: ``key`` (dotted, with its prefix), ``type``, ``default`` and ``allowed``
    as shown on the command line, and its ``help`` text ("" where it has none)."""
    key: str
    type: str
    default: str
    allowed: str
    help: str


def _type_name(hint) -> str:
    """``int``, ``List[float]``, ... of a type hint."""
    if hint is None:
        return "any"
    if typing.get_origin(hint) is None and isinstance(hint, type):
        return hint.__name__
    return str(hint).replace("typing.", "")


def _shown(value) -> str:
    """A value as typed in a ``key=value`` override (``true``, ``''``, ``[1.0, 2.0]``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value == "":
        return "''"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_shown(item) for item in value) + "]"
    return str(value)


def _default(item: dataclasses.Field):
    if item.default is not dataclasses.MISSING:
        return item.default
    if item.default_factory is not dataclasses.MISSING:
        return item.default_factory()
    return "???"


def _allowed(metadata) -> str:
    """The values a field's metadata allows, in words ("" when any value of its type will do)."""
    from svflash.config import allowed_range

    parts = []
    if metadata.get("choices") is not None:
        parts.append("one of " + "|".join(_shown(value) for value in metadata["choices"]))
    if metadata.get("item_choices") is not None:
        parts.append("items from " + ", ".join(map(str, metadata["item_choices"])))
    bounds = allowed_range(metadata)
    if bounds:
        parts.append(bounds)
    if metadata.get("positive"):
        parts.append("> 0")
    if metadata.get("length") is not None:
        parts.append(f"{metadata['length']} values")
    if metadata.get("output"):
        parts.append(f"a writable {metadata['output']} path")
    return ", ".join(parts)


def field_docs(config_cls: type, prefix: str = "", skip: Sequence[str] = ()) -> List[FieldDoc]:
    """The fields of dataclass ``config_cls`` (nested dataclasses expanded, ``skip`` left out)
    in declaration order; keys are ``prefix.name`` (``name`` without a prefix)."""
    hints = typing.get_type_hints(config_cls)
    docs = []
    for item in dataclasses.fields(config_cls):
        if item.name in skip:
            continue
        key = f"{prefix}.{item.name}" if prefix else item.name
        hint = hints.get(item.name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            docs += field_docs(hint, key)
            continue
        docs.append(FieldDoc(key, _type_name(hint), _shown(_default(item)), _allowed(item.metadata),
                             str(item.metadata.get("help", ""))))
    return docs


def format_field_docs(config_cls: type, prefix: str = "", skip: Sequence[str] = (), indent: str = "  ",
                      width: int = 100) -> List[str]:
    """``field_docs`` as lines: ``KEY: TYPE = DEFAULT  (ALLOWED)``, then the help text indented
    and wrapped at ``width`` columns."""
    lines = []
    for doc in field_docs(config_cls, prefix, skip):
        allowed = f"  ({doc.allowed})" if doc.allowed else ""
        lines.append(f"{indent}{doc.key}: {doc.type} = {doc.default}{allowed}")
        if doc.help:
            lines += textwrap.wrap(doc.help, width, initial_indent=indent + "    ", subsequent_indent=indent + "    ")
    return lines

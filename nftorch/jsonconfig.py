"""Frozen config dataclasses from JSON-style dicts: nested dataclasses from objects, tuples from lists."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Mapping

from .errors import ConfigError


def build_dataclass(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """``cls(**data)`` with nested dataclass fields built from dicts and lists made tuples where
    typed so; ConfigError naming ``where`` (a dotted path) on an unknown or bad field."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: must be a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)} (fields: {', '.join(fields)})")
    kwargs = {}
    for name, value in data.items():
        kinds = [hints[name]]
        if typing.get_origin(hints[name]) in (typing.Union, types.UnionType):
            kinds = [k for k in typing.get_args(hints[name]) if k is not type(None)]
        nested = next((k for k in kinds if dataclasses.is_dataclass(k)), None)
        if nested is not None and isinstance(value, Mapping):
            value = build_dataclass(nested, value, f"{where}.{name}")
        elif isinstance(value, list) and any(typing.get_origin(k) is tuple or k is tuple for k in kinds):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where}: {e}") from None

"""The planner's command-line options, generated from :class:`~nftorch.planner.MPCConfig`.

Every scalar setting of ``MPCConfig`` and of its groups is one ``nftorch run`` flag: the top-level
fields by their names, the grouped ones by their flat option names
(:data:`~nftorch.planner.config.OPTIONS`), ``--`` and dashes for underscores (``--samples``,
``--repair-rounds``, ``--link-aware/--no-link-aware``). The type, the choices and the help come
from the field itself (its annotation and its docstring entry), the default from the preset, so a
new field is a new flag and no flag can drift from its setting. A flag given sets its setting and
nothing else; a flag not given leaves the preset's value.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import re
import types
import typing
from enum import Enum
from typing import Any

from .errors import ConfigError

#: settings not on the command line: structured values (set them in Python or a campaign's
#: ``--planner-config`` file)
STRUCTURED = frozenset({"domain", "annealing", "wind_model", "refine_temps", "gains", "field"})

#: flags kept under their earlier, shorter names too
ALIASES = {"sampling_time_min": ["--sampling-time"], "turn_rate_limit_bank_deg": ["--turn-rate-bank-deg"],
           "terminal_range_nm": ["--terminal-range"], "repair_mode": ["--repair"]}

#: fields whose value is a registry name: the registry's names are the choices
def _registries() -> dict[str, list[str]]:
    from .costs import COSTS
    from .physics.control import CONTROL_LAWS
    from .planner.config import DTYPES

    return {"cost": sorted(COSTS), "dtype": sorted(DTYPES), "law": sorted(CONTROL_LAWS)}


@dataclasses.dataclass(frozen=True)
class Setting:
    """One command-line setting: its option ``name`` (a top-level field or a flat option), the
    dataclass and field it sets, its type and its docstring entry."""

    name: str
    owner: type
    field: str
    kind: Any
    doc: str

    @property
    def dest(self) -> str:
        return f"config_{self.name}"


def settings() -> list[Setting]:
    """Every setting on the command line, in the order of ``MPCConfig`` and its groups."""
    from .planner.config import GROUPS, OPTIONS, MPCConfig

    out = []
    top_hints = typing.get_type_hints(MPCConfig)
    for f in dataclasses.fields(MPCConfig):
        if f.name not in GROUPS and f.name not in STRUCTURED:
            out.append(Setting(f.name, MPCConfig, f.name, top_hints[f.name], field_doc(MPCConfig, f.name)))
    for name, path in OPTIONS.items():
        group, leaf = path.split(".")
        if name in STRUCTURED:
            continue
        cls = GROUPS[group]
        out.append(Setting(name, cls, leaf, typing.get_type_hints(cls)[leaf], field_doc(cls, leaf)))
    return out


def field_doc(cls: type, name: str) -> str:
    """The text of ``name``'s entry in the ``Attributes:`` section of ``cls``'s docstring, on one line."""
    doc = inspect.getdoc(cls) or ""
    match = re.search(rf"^ {{4}}{re.escape(name)}: (.*?)(?=^ {{4}}\w[\w, ]*: |\Z)", doc, re.M | re.S)
    if match is None:
        raise ConfigError(f"{cls.__name__}.{name} has no entry in its docstring's Attributes")
    return " ".join(match.group(1).split())


def plain_text(doc: str) -> str:
    """A docstring entry without its reST markup (``x`` -> x, :class:`~a.b.C` -> C)."""
    doc = re.sub(r":\w+:`~?(?:[\w.]*\.)?([^`.]+)`", r"\1", doc)
    return doc.replace("``", "")


def _optional(kind) -> tuple[Any, bool]:
    """``(T, True)`` for ``T | None``, else ``(kind, False)``."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(args) == 1 and len(args) < len(typing.get_args(kind)):
            return args[0], True
    return kind, False


def _parser_type(kind, optional: bool, name: str):
    """The argparse ``type`` of a setting: numbers (and ``none`` for an optional one) or text, checked
    by the config itself (the default config with this one value), so that a bad value is a usage
    error naming its flag; checks across settings come when the config is built."""
    def parse(text: str):
        value = _parse(text)
        from .planner.config import MPCConfig

        try:
            MPCConfig().with_options(**{name: value})
        except ConfigError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return value

    def _parse(text: str):
        if optional and text.lower() == "none":
            return None
        if kind is int:
            try:
                return int(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"must be an integer{' or none' if optional else ''}, got {text!r}")
        if kind is float:
            try:
                value = float(text)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise argparse.ArgumentTypeError(f"must be a finite number{' or none' if optional else ''}, "
                                                 f"got {text!r}")
            return value
        return text

    parse.__name__ = name  # argparse names the type in its errors
    return parse


def _show(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, Enum):
        return str(value.value)
    if isinstance(value, bool):
        return "on" if value else "off"
    return format(value, "g") if isinstance(value, float) else str(value)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per setting (module docstring), in an argument group of its own."""
    from .planner.config import MPCConfig

    default, paper = MPCConfig(), MPCConfig.paper()
    registries = _registries()
    group = parser.add_argument_group("planner settings (default: the preset's; `none` clears an optional one)")
    for s in settings():
        kind, optional = _optional(s.kind)
        flags = [f"--{s.name.replace('_', '-')}"] + ALIASES.get(s.name, [])
        ours, theirs = _show(get(default, s.name)), _show(get(paper, s.name))
        help_text = plain_text(s.doc).replace("%", "%%") + (f" [default {ours}; paper preset {theirs}]" if ours != theirs
                                                 else f" [default {ours}]")
        kw: dict[str, Any] = dict(dest=s.dest, default=argparse.SUPPRESS, help=help_text)
        if kind is bool:
            group.add_argument(*flags, action=argparse.BooleanOptionalAction, **kw)
            continue
        if isinstance(kind, type) and issubclass(kind, Enum):
            kw["choices"] = [m.value for m in kind]
        elif s.name in registries:
            kw["choices"] = registries[s.name]
        else:
            kw["type"] = _parser_type(kind, optional, s.name)
            kw["metavar"] = {int: "N", float: "X"}.get(kind, "VALUE")
        group.add_argument(*flags, **kw)


def given_options(args: argparse.Namespace) -> dict[str, Any]:
    """The settings given on the command line, as ``MPCConfig.with_options`` keywords."""
    return {s.name: getattr(args, s.dest) for s in settings() if hasattr(args, s.dest)}


def get(config, name: str) -> Any:
    """The value of setting ``name`` (a top-level field or a flat option) in ``config``."""
    from .planner.config import OPTIONS

    if name in OPTIONS:
        group, leaf = OPTIONS[name].split(".")
        return getattr(getattr(config, group), leaf)
    return getattr(config, name)

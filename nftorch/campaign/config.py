"""A campaign's configuration: what ``DIR/campaign.json`` records and a resume must match.

The planner is stored as the JSON of :class:`~nftorch.MPCConfig` (``MPCConfig.to_dict()``) without
its ``seed``, which every encounter sets to its own (:func:`~nftorch.campaign.spec.encounter_seed`).
:func:`planner_from_dict` turns such a dict (or a ``--planner-config`` file holding any subset of
the fields, nested ones such as ``refine`` or ``model`` as objects) back into an ``MPCConfig``,
so that every engine and a rerun build the planner from the same JSON.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ..errors import ConfigError

CAMPAIGN_FORMAT = 1


def _build(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """``cls(**data)`` with nested dataclass fields built from dicts and lists made tuples where typed so."""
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
            value = _build(nested, value, f"{where}.{name}")
        elif isinstance(value, list) and any(typing.get_origin(k) is tuple or k is tuple for k in kinds):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where}: {e}") from None


def planner_from_dict(data: Mapping[str, Any], seed: int = 0, where: str = "planner config"):
    """An :class:`~nftorch.MPCConfig` from JSON-style ``data`` (any subset of its fields) and ``seed``."""
    from ..planner import MPCConfig

    data = {k: v for k, v in data.items() if k != "seed"}
    return _build(MPCConfig, {**data, "seed": seed}, where)


def planner_to_dict(config) -> dict[str, Any]:
    """``config.to_dict()`` without the seed (each encounter has its own), as plain JSON values."""
    from ..io import to_jsonable

    d = to_jsonable(config.to_dict())
    d.pop("seed", None)
    return d


def load_planner_file(path: str | Path) -> dict[str, Any]:
    """The JSON object of a ``--planner-config`` file (MPCConfig fields); ConfigError naming the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"--planner-config {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"--planner-config {path}: not a readable JSON file ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--planner-config {path}: must hold a JSON object of MPCConfig fields")
    planner_from_dict(data, where=f"--planner-config {path}")  # validate now, before any encounter
    return data


@dataclass(frozen=True)
class CampaignConfig:
    """What makes two runs the same campaign (``DIR/campaign.json``); workers and engine are not part of it.

    Attributes:
        spec: the SPEC as given (informative; the encounter set is compared by ``digest``).
        seed: the campaign seed every encounter's planner seed is derived from.
        planner: ``MPCConfig`` JSON without ``seed`` (:func:`planner_to_dict`).
        faults: ``--fault`` specs applied to every encounter (fault noise seeded with the encounter seed).
        encounter_count, digest: size and sha256 of the encounter set (ids and seeds).
    """

    spec: str
    seed: int
    planner: dict[str, Any]
    faults: tuple[str, ...] = ()
    encounter_count: int = 0
    digest: str = ""
    format: int = CAMPAIGN_FORMAT
    identity: tuple[str, ...] = field(default=("seed", "planner", "faults", "encounter_count", "digest", "format"),
                                      repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {"format": self.format, "spec": self.spec, "seed": self.seed, "planner": self.planner,
                "faults": list(self.faults), "encounter_count": self.encounter_count, "digest": self.digest}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str) -> "CampaignConfig":
        try:
            return cls(spec=d["spec"], seed=d["seed"], planner=d["planner"], faults=tuple(d.get("faults", ())),
                       encounter_count=d["encounter_count"], digest=d["digest"], format=d.get("format", 0))
        except (KeyError, TypeError) as e:
            raise ConfigError(f"{where}: not a campaign config (missing {e})") from None

    def differences(self, other: "CampaignConfig") -> list[str]:
        """The identity fields on which ``self`` and ``other`` differ (planner fields by dotted name)."""
        out = []
        a, b = self.to_dict(), other.to_dict()
        for key in self.identity:
            if key == "planner":
                out += [f"planner.{k}" for k in sorted(set(a[key]) | set(b[key]))
                        if a[key].get(k) != b[key].get(k)]
            elif a[key] != b[key]:
                out.append("encounters" if key in ("digest", "encounter_count") else key)
        return sorted(set(out))

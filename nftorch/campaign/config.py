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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ..errors import ConfigError

CAMPAIGN_FORMAT = 1


def planner_from_dict(data: Mapping[str, Any], seed: int = 0, where: str = "planner config"):
    """An :class:`~nftorch.MPCConfig` from JSON-style ``data`` (any subset of its fields) and ``seed``."""
    from ..planner import MPCConfig

    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: must be a JSON object, got {type(data).__name__}")
    data = {k: v for k, v in data.items() if k != "seed"}
    return MPCConfig.from_dict({**data, "seed": seed}, where)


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
            planner = d["planner"]
            config = cls(spec=d["spec"], seed=d["seed"], planner=planner, faults=tuple(d.get("faults", ())),
                         encounter_count=d["encounter_count"], digest=d["digest"], format=d.get("format", 0))
        except (KeyError, TypeError) as e:
            raise ConfigError(f"{where}: not a campaign config (missing {e})") from None
        # the planner as today's MPCConfig writes it (a file written before the settings were
        # grouped holds them flat: MPCConfig.from_dict reads both)
        return dataclasses.replace(config, planner=planner_to_dict(planner_from_dict(planner, where=f"{where}: planner")))

    def differences(self, other: "CampaignConfig") -> list[str]:
        """The identity fields on which ``self`` and ``other`` differ (planner fields by dotted name)."""
        out = []
        a, b = self.to_dict(), other.to_dict()
        for key in self.identity:
            if key == "planner":
                pa, pb = _flatten(a[key], "planner"), _flatten(b[key], "planner")
                out += [k for k in sorted(set(pa) | set(pb)) if pa.get(k) != pb.get(k)]
            elif a[key] != b[key]:
                out.append("encounters" if key in ("digest", "encounter_count") else key)
        return sorted(set(out))


def _flatten(d: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """Nested dicts as one dict of dotted names (``planner.search.samples``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}.{k}"))
        else:
            out[f"{prefix}.{k}"] = v
    return out

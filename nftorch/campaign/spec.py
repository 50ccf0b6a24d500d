"""A campaign's encounter set: the SPEC string parsed into :class:`Encounter` records.

SPEC forms:

* ``FAMILY-N:S0-S1`` or ``FAMILY-N0..N1:S0-S1`` with FAMILY ``traffic`` or ``random``: one
  encounter per seed ``s`` in ``S0..S1`` (both ends included), with ``N0 + s mod (N1 - N0 + 1)``
  aircraft, named ``FAMILY-{n}-s{s}`` and built by :func:`nftorch.resolve_scenario`. So
  ``traffic-2..30:0-9999`` is 10,000 encounters, each aircraft count 2..30 equally often, and a
  seed gives the same scenario whatever range it is part of. ``:S`` alone is one seed.
* ``ring-N`` or ``ring-N0..N1``: one ``ring-n`` per count (rings have no seed).
* a directory: every ``*.json`` scenario file in it (sorted by name), id = the file name.
* a ``.json`` file: that one scenario file.
* any other file: a list file, one scenario per line (a built-in name such as ``random-4-s7`` or
  ``paper3``, or a path relative to the list file); blank lines and ``#`` comments are skipped.
* a built-in scenario name (``paper3``, ``random-4-s7``, ...): that one encounter.

Every encounter has an ``id`` (unique in the campaign: the scenario name, file name or list
line), the ``source`` :func:`~nftorch.resolve_scenario` builds it from (a built-in name or an
absolute path) and its own planner ``seed``, derived from the campaign seed and the id
(:func:`encounter_seed`). A scenario file is not read here: a missing or malformed one fails in
its own encounter, which records the error.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError

#: families whose scenarios take a seed, and how an (aircraft count, seed) pair is named
SEEDED_FAMILIES = {"traffic": "traffic-{n}-s{seed}", "random": "random-{n}-s{seed}"}
MAX_ENCOUNTERS = 10_000_000

_FAMILY_RE = re.compile(r"(?P<family>[a-z]+)-(?P<n0>\d{1,6})(?:\.\.(?P<n1>\d{1,6}))?"
                        r"(?::(?P<s0>\d{1,18})(?:-(?P<s1>\d{1,18}))?)?")


_BUILTIN_RE = re.compile(r"ring-\d{1,6}|[a-z]+-\d{1,6}-s\d{1,18}")


@dataclass(frozen=True)
class Encounter:
    """One encounter of a campaign: ``id`` (its key in results.jsonl), what to build it from, its seed."""

    id: str
    source: str
    seed: int


def encounter_seed(campaign_seed: int, encounter_id: str) -> int:
    """The planner seed of encounter ``encounter_id``: 63 bits of ``SeedSequence([campaign_seed,
    sha256(id)])``, so it depends on the campaign seed and the id only (not on the worker, the
    engine or which other encounters the SPEC holds)."""
    digest = hashlib.sha256(encounter_id.encode("utf-8")).digest()
    words = [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 32, 4)]
    state = np.random.SeedSequence([int(campaign_seed), *words]).generate_state(2, dtype=np.uint32)
    return (int(state[0]) << 31) ^ int(state[1])  # < 2**63


def _family(m: re.Match, spec: str) -> list[tuple[str, str]]:
    family = m["family"]
    n0 = int(m["n0"])
    n1 = int(m["n1"]) if m["n1"] is not None else n0
    if not 1 <= n0 <= n1:
        raise ConfigError(f"encounters {spec!r}: aircraft range {n0}..{n1} must have 1 <= N0 <= N1")
    if family == "ring":
        if m["s0"] is not None:
            raise ConfigError(f"encounters {spec!r}: ring scenarios have no seed; write ring-{n0}..{n1}")
        names = [f"ring-{n}" for n in range(n0, n1 + 1)]
        return [(name, name) for name in names]
    if family not in SEEDED_FAMILIES:
        raise ConfigError(f"encounters {spec!r}: unknown family {family!r} "
                          f"(families: {', '.join(sorted(SEEDED_FAMILIES))}, ring)")
    if m["s0"] is None:
        raise ConfigError(f"encounters {spec!r}: {family} needs a seed range, e.g. {family}-{n0}..{n1}:0-99")
    s0 = int(m["s0"])
    s1 = int(m["s1"]) if m["s1"] is not None else s0
    if s1 < s0:
        raise ConfigError(f"encounters {spec!r}: seed range {s0}-{s1} is empty (S1 < S0)")
    if s1 - s0 + 1 > MAX_ENCOUNTERS:
        raise ConfigError(f"encounters {spec!r}: {s1 - s0 + 1} encounters, at most {MAX_ENCOUNTERS}")
    span = n1 - n0 + 1
    pattern = SEEDED_FAMILIES[family]
    names = [pattern.format(n=n0 + s % span, seed=s) for s in range(s0, s1 + 1)]
    return [(name, name) for name in names]


def _is_builtin(name: str) -> bool:
    """Is ``name`` a built-in scenario name (``paper3``, ``ring-N``, ``random-N-sSEED``, ``traffic-N-sSEED``)?"""
    from ..scenario import BUILTIN_SCENARIOS

    return name in BUILTIN_SCENARIOS or _BUILTIN_RE.fullmatch(name) is not None


def _list_file(path: Path) -> list[tuple[str, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"encounters {path}: cannot read the list file: {e}") from None
    out = []
    for line in text.splitlines():
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        if _is_builtin(entry):
            out.append((entry, entry))
        else:
            target = Path(entry) if os.path.isabs(entry) else path.parent / entry
            out.append((entry, os.path.abspath(target)))
    if not out:
        raise ConfigError(f"encounters {path}: the list file names no scenario")
    return out


def parse_spec(spec: str, campaign_seed: int = 0) -> list[Encounter]:
    """The encounters of ``spec`` (see the module docstring), in SPEC order, each with its seed.

    ConfigError, naming the SPEC, if it is none of the forms or two encounters share an id.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError("encounters: SPEC must be a non-empty string (e.g. traffic-2..30:0-999)")
    spec = spec.strip()
    if isinstance(campaign_seed, bool) or not isinstance(campaign_seed, int) or campaign_seed < 0:
        raise ConfigError(f"campaign seed must be a non-negative integer, got {campaign_seed!r}")
    path = Path(spec)
    if (m := _FAMILY_RE.fullmatch(spec)) is not None:
        pairs = _family(m, spec)
    elif _is_builtin(spec):
        pairs = [(spec, spec)]
    elif path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".json" and p.is_file())
        if not files:
            raise ConfigError(f"encounters {spec!r}: directory holds no *.json scenario file")
        pairs = [(p.name, os.path.abspath(p)) for p in files]
    elif path.is_file():
        pairs = [(path.name, os.path.abspath(path))] if path.suffix == ".json" else _list_file(path)
    else:
        raise ConfigError(
            f"encounters {spec!r}: not a family range (traffic-2..30:0-999, random-2..12:0-99, ring-8..32), "
            f"a built-in scenario name, a directory of scenario files or a list file")
    seen: set[str] = set()
    for ident, _ in pairs:
        if ident in seen:
            raise ConfigError(f"encounters {spec!r}: {ident!r} appears twice (encounter ids must be unique)")
        seen.add(ident)
    return [Encounter(ident, source, encounter_seed(campaign_seed, ident)) for ident, source in pairs]


def encounters_digest(encounters: list[Encounter]) -> str:
    """sha256 over the ids and seeds: two SPECs with the same digest are the same encounter set."""
    h = hashlib.sha256()
    for e in encounters:
        h.update(f"{e.id}\0{e.seed}\n".encode("utf-8"))
    return h.hexdigest()

"""The optional dependencies of :mod:`nftorch.adsb` (the ``traffic`` extra), checked before use."""

from __future__ import annotations

import importlib.util

from ..errors import ConfigError

#: the install command named by every "missing dependency" error
INSTALL = 'pip install -e ".[traffic]"'
#: how a module is looked up (a name the tests can replace to play a machine without the extra)
find_spec = importlib.util.find_spec


def require(*modules: str, why: str = "importing ADS-B recordings") -> None:
    """Raise ConfigError naming the extra if any of ``modules`` cannot be imported."""
    missing = [m for m in modules if find_spec(m) is None]
    if missing:
        raise ConfigError(f"{why} needs the optional dependencies {', '.join(missing)}: {INSTALL}")


def has(module: str) -> bool:
    """True if ``module`` is importable (without importing it)."""
    return find_spec(module) is not None

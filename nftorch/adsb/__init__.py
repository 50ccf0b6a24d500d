"""Scenarios from recorded ADS-B: ``nftorch import-adsb`` and :func:`import_adsb`.

    from nftorch.adsb import import_adsb
    snaps = import_adsb("switzerland", "2018-08-01T10:00", "scenarios/")   # a traffic sample
    snaps[0].scenario, snaps[0].recorded, snaps[0].paths
    by_level = import_adsb_by_level("switzerland", "all", "scenarios/")     # scenarios/fl340/, ... fl380/

Modules: ``read`` (state vectors from CSV / Parquet / ``traffic``), ``project`` (the sector's
azimuthal equidistant plane, headings), ``snapshot`` (which aircraft, their destinations),
``recorded`` (the recorded trajectories as CSV), ``times`` (``--at``), ``importer`` (files),
``cli`` (the subcommand). Needs the optional extra ``pip install -e ".[traffic]"`` (pandas,
pyarrow, pyproj, traffic); importing this package does not, calling it does.
"""

from __future__ import annotations

from ._deps import INSTALL, require


def import_adsb(source, at, out, **kwargs):
    """See :func:`nftorch.adsb.importer.import_adsb`."""
    require("pandas", "pyproj")
    from .importer import import_adsb as _import

    return _import(source, at, out, **kwargs)


def import_adsb_by_level(source, at, out, **kwargs):
    """See :func:`nftorch.adsb.importer.import_adsb_by_level`."""
    require("pandas", "pyproj")
    from .importer import import_adsb_by_level as _import

    return _import(source, at, out, **kwargs)


__all__ = ["import_adsb", "import_adsb_by_level", "INSTALL", "require"]

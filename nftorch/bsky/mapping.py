"""The planar -> BlueSky mapping (:class:`BlueSkyMapping`, headings, the mapping's error bounds), the
same mapping centred anywhere (:class:`ScnPlane`),
BlueSky's ISA speed conversions and the TAS speed limits of the ``OPENAP`` run
(:func:`performance_tas_limits_kt`), repeated so that none of them needs BlueSky (see :mod:`nftorch.bsky`)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

#: BlueSky's constants (bluesky.tools.aero), repeated so the mapping needs no BlueSky
KTS_MS = 0.514444  # BlueSky's m/s per knot
FT_M = 0.3048
NM_M = 1852.0
R_EARTH_M = 6371000.0
_P0, _RHO0, _R_AIR = 101325.0, 1.225, 287.05287
_T0, _TSTRAT = 288.15, 216.65


# --------------------------------------------------------------------------------- mapping
@dataclass(frozen=True)
class BlueSkyMapping:
    """How a planar scenario becomes BlueSky traffic.

    Attributes:
        deg_per_nm: degrees of latitude/longitude per planar nm (1/60: 1 nm = one arc-minute).
        flight_level: the one flight level of every aircraft (hundreds of ft).
        actype: the ICAO aircraft type given to ``CRE`` (the paper's A321).
        arrival_radius_nm: ``Delta``, as nftorch's ``ModelConfig.arrival_radius_nm``.
    """

    deg_per_nm: float = 1.0 / 60.0
    flight_level: int = 330
    actype: str = "A321"
    arrival_radius_nm: float = 2.0

    def __post_init__(self) -> None:
        from ..errors import ConfigError

        if not (isinstance(self.deg_per_nm, (int, float)) and 0 < self.deg_per_nm <= 1.0):
            raise ConfigError(f"deg_per_nm must be in (0, 1], got {self.deg_per_nm!r}")
        if isinstance(self.flight_level, bool) or not isinstance(self.flight_level, int) \
                or not 10 <= self.flight_level <= 600:
            raise ConfigError(f"flight_level must be an integer in [10, 600], got {self.flight_level!r}")
        if not (isinstance(self.actype, str) and self.actype.isalnum() and len(self.actype) <= 8):
            raise ConfigError(f"actype must be a short alphanumeric ICAO type, got {self.actype!r}")
        if not (isinstance(self.arrival_radius_nm, (int, float)) and 0 < self.arrival_radius_nm < 100):
            raise ConfigError(f"arrival_radius_nm must be in (0, 100), got {self.arrival_radius_nm!r}")

    @property
    def altitude_ft(self) -> float:
        return 100.0 * self.flight_level

    @property
    def altitude_m(self) -> float:
        return self.altitude_ft * FT_M

    def to_latlon(self, x_nm: Any, y_nm: Any) -> tuple[Any, Any]:
        """Planar ``(x, y)`` nm -> ``(lat, lon)`` degrees (scalars or numpy arrays)."""
        return y_nm * self.deg_per_nm, x_nm * self.deg_per_nm

    def to_planar(self, lat: Any, lon: Any) -> tuple[Any, Any]:
        """``(lat, lon)`` degrees -> planar ``(x, y)`` nm: the exact inverse of :meth:`to_latlon`."""
        return lon / self.deg_per_nm, lat / self.deg_per_nm

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def math_to_compass_deg(heading_deg: float) -> float:
    """Mathematical heading (counter-clockwise from east) -> compass heading (clockwise from
    north), in [0, 360)."""
    h = (90.0 - float(heading_deg)) % 360.0
    return 0.0 if h >= 360.0 or h == 0.0 else h


def compass_to_math_deg(heading_deg: Any) -> Any:
    """Compass heading -> mathematical heading in [0, 360) (scalar or numpy array)."""
    return (90.0 - heading_deg) % 360.0


def mapping_error_bounds(extent_nm: float, deg_per_nm: float = 1.0 / 60.0) -> tuple[float, float]:
    """``(lo, hi)``: the ratio of BlueSky's distance to the planar distance for displacements
    within ``|y| <= extent_nm`` (BlueSky's sphere of radius 6371 km; short-range limit)."""
    nm_per_deg = R_EARTH_M * math.pi / 180.0 / NM_M  # 60.0405 nm per degree on BlueSky's sphere
    k = nm_per_deg * deg_per_nm
    return k * math.cos(math.radians(extent_nm * deg_per_nm)), k


# ------------------------------------------------------------------------- a plane anywhere
@dataclass(frozen=True)
class ScnPlane:
    """The export's mapping centred on ``(lat_deg, lon_deg)``: BlueSky's sphere rotated so that
    the centre is at (0, 0) with north up there, then :meth:`BlueSkyMapping.to_planar`.

    The rotation keeps every distance on the sphere, so BlueSky's distances and planar ones agree
    within :func:`mapping_error_bounds` of the largest distance from the centre, at any latitude.
    Centred on (0, 0) it is the identity: :meth:`xy_nm` is ``mapping.to_planar`` and headings are not
    turned, exactly (the frame of ``export-scn`` and of :func:`~nftorch.bsky.run_bluesky`).
    ``import-scn`` reads files in it and ``RESO NFTORCH`` flies BlueSky's traffic in it."""

    lat_deg: float = 0.0
    lon_deg: float = 0.0
    mapping: BlueSkyMapping = dataclasses.field(default_factory=BlueSkyMapping)

    def __post_init__(self) -> None:
        from ..adsb.project import check_centre

        check_centre(self.lat_deg, self.lon_deg)

    @property
    def identity(self) -> bool:
        return self.lat_deg == 0.0 and self.lon_deg == 0.0

    def _rotate(self, v: tuple[float, float, float]) -> tuple[float, float, float]:
        """A vector of the sphere in the frame whose (0, 0) is the centre."""
        p0, l0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        x, y, z = v
        x, y = x * math.cos(l0) + y * math.sin(l0), -x * math.sin(l0) + y * math.cos(l0)
        return x * math.cos(p0) + z * math.sin(p0), y, -x * math.sin(p0) + z * math.cos(p0)

    def _unrotate(self, v: tuple[float, float, float]) -> tuple[float, float, float]:
        """The inverse of :meth:`_rotate`."""
        p0, l0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        x, y, z = v
        x, z = x * math.cos(p0) - z * math.sin(p0), x * math.sin(p0) + z * math.cos(p0)
        return x * math.cos(l0) - y * math.sin(l0), x * math.sin(l0) + y * math.cos(l0), z

    @staticmethod
    def _latlon_of(v: tuple[float, float, float]) -> tuple[float, float]:
        x, y, z = v
        return math.degrees(math.asin(max(-1.0, min(1.0, z)))), math.degrees(math.atan2(y, x))

    @staticmethod
    def _unit(lat: float, lon: float) -> tuple[float, float, float]:
        p, lam = math.radians(lat), math.radians(lon)
        return math.cos(p) * math.cos(lam), math.cos(p) * math.sin(lam), math.sin(p)

    def latlon_centred(self, lat: float, lon: float) -> tuple[float, float]:
        """``(lat, lon)`` degrees in the rotated frame (the centre at (0, 0))."""
        if self.identity:
            return lat, lon
        return self._latlon_of(self._rotate(self._unit(lat, lon)))

    def xy_nm(self, lat: float, lon: float) -> tuple[float, float]:
        """Planar ``(x, y)`` nm of a position."""
        return self.mapping.to_planar(*self.latlon_centred(lat, lon))

    def latlon(self, x_nm: float, y_nm: float) -> tuple[float, float]:
        """``(lat, lon)`` degrees of a planar position: the inverse of :meth:`xy_nm` (longitude in
        (-180, 180], up to rounding)."""
        clat, clon = self.mapping.to_latlon(x_nm, y_nm)
        if self.identity:
            return clat, clon
        return self._latlon_of(self._unrotate(self._unit(clat, clon)))

    def north_turn_deg(self, lat: float, lon: float) -> float:
        """The compass angle, in the rotated frame, of true north at a position (0 for the identity)."""
        if self.identity:
            return 0.0
        p, lam = math.radians(lat), math.radians(lon)
        north = self._rotate((-math.sin(p) * math.cos(lam), -math.sin(p) * math.sin(lam), math.cos(p)))
        rp, rl = (math.radians(v) for v in self.latlon_centred(lat, lon))
        n2 = (-math.sin(rp) * math.cos(rl), -math.sin(rp) * math.sin(rl), math.cos(rp))
        e2 = (-math.sin(rl), math.cos(rl), 0.0)
        dot = lambda a, b: sum(u * w for u, w in zip(a, b))  # noqa: E731
        return math.degrees(math.atan2(dot(north, e2), dot(north, n2)))

    def heading_deg(self, lat: float, lon: float, compass_deg: float) -> float:
        """nftorch's heading (counter-clockwise from east, [0, 360)) of a true compass heading at a position."""
        h = float(compass_to_math_deg(compass_deg + self.north_turn_deg(lat, lon)))
        return 0.0 if h >= 360.0 else h

    def compass_deg(self, lat: float, lon: float, heading_deg: float) -> float:
        """The true compass heading ([0, 360)) at a position of nftorch's heading ``heading_deg``: the
        inverse of :meth:`heading_deg` (the identity gives :func:`math_to_compass_deg`, exactly)."""
        c = math_to_compass_deg(heading_deg)
        if self.identity:
            return c
        c = (c - self.north_turn_deg(lat, lon)) % 360.0
        return 0.0 if c >= 360.0 else c

    # arrays (one entry per aircraft): the identity as the mapping's array arithmetic, exactly
    def planar(self, lat: Any, lon: Any) -> tuple[Any, Any]:
        """:meth:`xy_nm` of arrays of positions (NaN in, NaN out)."""
        import numpy as np

        lat, lon = np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
        if self.identity:
            return self.mapping.to_planar(lat, lon)
        x, y = np.full(lat.shape, np.nan), np.full(lat.shape, np.nan)
        for i in np.ndindex(lat.shape):
            if math.isfinite(lat[i]) and math.isfinite(lon[i]):
                x[i], y[i] = self.xy_nm(float(lat[i]), float(lon[i]))
        return x, y

    def north_turns_deg(self, lat: Any, lon: Any) -> Any:
        """:meth:`north_turn_deg` of arrays of positions (zeros for the identity)."""
        import numpy as np

        lat, lon = np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
        out = np.zeros(lat.shape)
        if not self.identity:
            for i in np.ndindex(lat.shape):
                out[i] = self.north_turn_deg(float(lat[i]), float(lon[i]))
        return out


def range_middle(lats: Sequence[float], lons: Sequence[float]) -> tuple[float, float]:
    """The middle of the latitude and longitude ranges of some positions (``import-scn``'s and ``RESO
    NFTORCH``'s default centre; positions across the antimeridian are not unwrapped)."""
    return (min(lats) + max(lats)) / 2.0, (min(lons) + max(lons)) / 2.0


# ----------------------------------------------------------------- ISA (as bluesky.tools.aero)
def _atmos(h_m: float) -> tuple[float, float, float]:
    """``(p, rho, T)`` at altitude ``h_m``, BlueSky's ``vatmos`` formulas."""
    T = max(_T0 - 0.0065 * h_m, _TSTRAT)
    rhotrop = 1.225 * (T / 288.15) ** 4.256848030018761
    rho = rhotrop * math.exp(-max(0.0, h_m - 11000.0) / 6341.552161)
    return rho * _R_AIR * T, rho, T


def tas_to_cas_kt(tas_kt: float, altitude_ft: float) -> float:
    """True -> calibrated airspeed (kt) in ISA, as BlueSky's ``vtas2cas`` (with its knot)."""
    p, rho, _ = _atmos(altitude_ft * FT_M)
    tas = tas_kt * KTS_MS
    qdyn = p * ((1.0 + rho * tas * tas / (7.0 * p)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * _P0 / _RHO0 * ((qdyn / _P0 + 1.0) ** (2.0 / 7.0) - 1.0)) / KTS_MS


def cas_to_tas_kt(cas_kt: float, altitude_ft: float) -> float:
    """Calibrated -> true airspeed (kt) in ISA, as BlueSky's ``vcas2tas``."""
    p, rho, _ = _atmos(altitude_ft * FT_M)
    cas = cas_kt * KTS_MS
    qdyn = _P0 * ((1.0 + _RHO0 * cas * cas / (7.0 * _P0)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * p / rho * ((1.0 + qdyn / p) ** (2.0 / 7.0) - 1.0)) / KTS_MS


def tas_to_mach(tas_kt: float, altitude_ft: float) -> float:
    _, _, T = _atmos(altitude_ft * FT_M)
    return tas_kt * KTS_MS / math.sqrt(1.4 * _R_AIR * T)


def mach_to_tas_kt(mach: float, altitude_ft: float) -> float:
    """Mach -> true airspeed (kt) in ISA, as BlueSky's ``vmach2tas``."""
    _, _, T = _atmos(altitude_ft * FT_M)
    return mach * math.sqrt(1.4 * _R_AIR * T) / KTS_MS


def performance_tas_limits_kt(cas_limits_kt: tuple[float, float], mmo: float, altitude_ft: float,
                              envelope_kt: tuple[float, float]) -> tuple[float, float]:
    """The TAS speed limits ``(lo, hi)`` (kt) that an ``OPENAP`` run of :func:`~nftorch.bsky.run_bluesky`
    gives an aircraft: the performance model's CAS limits ``cas_limits_kt`` and its maximum Mach ``mmo``
    at ``altitude_ft`` as true airspeeds, intersected with the scenario's TAS ``envelope_kt``.

    BlueSky's OpenAP A321 (CAS 136.1-322.7 kt, MMO 0.79) at FL330 flies 231.9-459.5 kt TAS, so in
    the envelope [366, 540] it gets (366, 459.5): M0.79 is 459.5 kt there, 540 kt would be M0.93.
    The run's worker computes the same with BlueSky's own ``aero`` and the run checks that they agree.
    An empty intersection gives ``lo > hi``."""
    lo = max(cas_to_tas_kt(cas_limits_kt[0], altitude_ft), envelope_kt[0])
    hi = min(cas_to_tas_kt(cas_limits_kt[1], altitude_ft), mach_to_tas_kt(mmo, altitude_ft), envelope_kt[1])
    return lo, hi

"""Units: the one place that defines them.

Interface units (scenario files, results, plots, CLI): lengths in nautical miles (nm), speeds in
knots (kt), time in minutes (min), headings in degrees, mathematical convention (counter-clockwise
from +x = east).

Internal units (field, control law, dynamics, rollout): lengths normalised by the workspace radius
``R = r_world`` (so the workspace is the unit disc), time in minutes, headings in radians, speeds in
``R`` per minute. Conversions happen only through the functions below, at the edges.
"""

from __future__ import annotations

import math

import torch

#: minutes per hour: 1 kt = 1 nm/h = 1/60 nm/min
MIN_PER_HOUR = 60.0
#: seconds per minute: rates of speed are in kt per second
S_PER_MIN = 60.0
#: metres per international nautical mile
M_PER_NM = 1852.0
#: standard gravity in nm/min^2 (9.80665 m/s^2 * 3600 s^2/min^2 / 1852 m/nm)
G_NM_PER_MIN2 = 9.80665 * 3600.0 / M_PER_NM
#: the paper's nominal cruise speed (its A321s), kt: built-in scenarios, and the speed at which a
#: bank-angle turn-rate limit is evaluated
NOMINAL_SPEED_KT = 454.0


def kt_to_nm_per_min(speed_kt):
    return speed_kt / MIN_PER_HOUR


def nm_per_min_to_kt(speed):
    return speed * MIN_PER_HOUR


def deg_to_rad(angle_deg):
    return angle_deg * (math.pi / 180.0)


def rad_to_deg(angle_rad):
    return angle_rad * (180.0 / math.pi)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap radians to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def bank_limited_turn_rate(bank_deg: float, speed_kt: float) -> float:
    """Turn rate (rad/min) of a coordinated turn, ``omega = g tan(phi) / V``."""
    return G_NM_PER_MIN2 * math.tan(deg_to_rad(bank_deg)) / kt_to_nm_per_min(speed_kt)


def lateral_accel_internal(bank_deg: float, radius_nm: float) -> float:
    """``g tan(phi)`` of a coordinated turn at bank ``phi``, in internal units (``R`` per minute squared)."""
    return G_NM_PER_MIN2 * math.tan(deg_to_rad(bank_deg)) / radius_nm


def accel_internal(accel_kt_s, radius_nm: float):
    """A longitudinal acceleration in kt per second, in internal units (``R`` per minute squared):
    1 kt/s is 60 kt/min, i.e. 1 nm/min per minute."""
    return kt_to_nm_per_min(accel_kt_s * 60.0) / radius_nm


def state_to_internal(state_phys: torch.Tensor, radius_nm: float) -> torch.Tensor:
    """``(..., 4)`` ``[x_nm, y_nm, heading_rad, speed_kt]`` -> normalised ``[x, y, theta, u]``."""
    scale = state_phys.new_tensor([1.0 / radius_nm, 1.0 / radius_nm, 1.0, 1.0 / (MIN_PER_HOUR * radius_nm)])
    return state_phys * scale


def state_to_physical(state: torch.Tensor, radius_nm: float) -> torch.Tensor:
    """Normalised ``(..., 4)`` ``[x, y, theta, u]`` -> ``[x_nm, y_nm, heading_rad, speed_kt]``."""
    scale = state.new_tensor([radius_nm, radius_nm, 1.0, MIN_PER_HOUR * radius_nm])
    return state * scale

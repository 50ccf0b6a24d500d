"""On-board backup: the saturated dipolar law with an MVP escape on ADS-B state (issue 33).

The law ``"dnf-mvp"`` (:class:`MVPBackupLaw`) is the default saturated dipolar law
(:class:`~nftorch.physics.control.SaturatedDipolarNFLaw`, eq. (7)-(11)) everywhere but for the
aircraft that see a conflict. Every substep, from the positions and velocities of the aircraft
flying within ``sensing_range_nm`` of it (what ADS-B gives it), each aircraft computes BlueSky's MVP
resolution ``dv`` (:func:`~nftorch.physics.mvp.mvp_resolution`) over its conflicts: pairs whose
CPA is closer than ``r_i + r_j + margin_nm`` and whose intrusion starts within ``look_ahead_min``.
An aircraft with a conflict replaces the law's commands by a move to the target velocity
``v_t = u J + dv``::

    omega = -K_theta wrap(theta - atan2(v_t))                 turn towards its heading, as (7b)
    a     = (K_b + M) (|v_t| - u)                             speed towards its magnitude

and the vehicle saturates them (:func:`~nftorch.physics.dynamics.step_components`): the turn rate
at the bank limit ``g tan(phi) / u``, the speed at the envelope and its change at the acceleration
limit. An aircraft without a conflict flies the default law's commands, bit for bit.

The law keeps the fused substep (it changes no method of the built-in law): the rollout asks it for
an :meth:`~MVPBackupLaw.onboard_filter` on the scenario's radii and length scale
(:func:`nftorch.rollout.rollout`), which the substep applies to the law's output
(:func:`nftorch.physics.substep.substep`). No state is kept from one substep to the next.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import ConfigError
from .control import ControlGains, ControlOutput, SaturatedDipolarNFLaw, register_control_law
from .mvp import mvp_resolution


@dataclass(frozen=True)
class MVPBackup:
    """The backup's view and rule (interface units).

    Attributes:
        look_ahead_min: ``T``: a conflict whose intrusion starts later than this is not acted on.
        margin_nm: added to ``r_i + r_j`` for the zone a conflict is detected and resolved on.
        sensing_range_nm: ADS-B reception: an aircraft sees the others within this distance.
    """

    look_ahead_min: float = 5.0
    margin_nm: float = 1.0
    sensing_range_nm: float = 40.0

    def __post_init__(self) -> None:
        for name in ("look_ahead_min", "sensing_range_nm"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"MVP backup {name} must be a positive number, got {value!r}")
        if not (isinstance(self.margin_nm, (int, float)) and math.isfinite(self.margin_nm) and self.margin_nm >= 0):
            raise ConfigError(f"MVP backup margin_nm must be a non-negative number, got {self.margin_nm!r}")


class MVPFilter:
    """The backup on the substep's components (aircraft first, each ``(A, B)``): the law's output with
    the MVP escape for the aircraft in conflict (module docstring). Internal units: ``radii`` ``(A,)``
    normalised, ``look_ahead`` minutes, ``margin`` and ``sensing_range`` normalised lengths."""

    def __init__(self, gains: ControlGains, radii: torch.Tensor, look_ahead: float, margin: float,
                 sensing_range: float):
        self.gains, self.radii = gains, radii
        self.look_ahead, self.margin, self.sensing_range = look_ahead, margin, sensing_range

    def __call__(self, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, u: torch.Tensor,
                 cos_t: torch.Tensor, sin_t: torch.Tensor, active: torch.Tensor,
                 control: ControlOutput) -> ControlOutput:
        g = self.gains
        vx, vy = u * cos_t, u * sin_t  # (A, B)
        res = mvp_resolution(torch.stack((x, y), -1).transpose(0, 1), torch.stack((vx, vy), -1).transpose(0, 1),
                             active.t(), self.radii, look_ahead=self.look_ahead, margin=self.margin,
                             sensing_range=self.sensing_range)
        conflict = res.conflict.t()  # (A, B)
        tx, ty = vx + res.dv[..., 0].t(), vy + res.dv[..., 1].t()  # target velocity
        target = torch.atan2(ty, tx)
        turn = torch.remainder(theta - target + math.pi, 2.0 * math.pi)  # wrap(theta - target) + pi
        omega = g.k_theta * math.pi - g.k_theta * turn
        rate = g.k_b + g.m
        forcing = rate * torch.hypot(tx, ty)
        return ControlOutput(torch.where(conflict, forcing, control.forcing),
                             torch.where(conflict, torch.full_like(control.damping, rate), control.damping),
                             torch.where(conflict, omega, control.omega))


@register_control_law
class MVPBackupLaw(SaturatedDipolarNFLaw):
    """The saturated dipolar law with the MVP escape of :class:`MVPBackup` (module docstring).

    Called as ``law(state, field, goal)`` it is the default law: the escape needs who is flying, the
    protected radii and the length scale, which the rollout hands to :meth:`onboard_filter`.
    """

    name = "dnf-mvp"

    def __init__(self, gains: ControlGains | None = None, backup: MVPBackup | None = None):
        super().__init__(gains)
        self.backup = backup or MVPBackup()

    def onboard_filter(self, radii: torch.Tensor, length_scale_nm: float) -> MVPFilter:
        """The backup on a scenario's protected radii ``(A,)`` (internal units) and workspace radius."""
        b = self.backup
        return MVPFilter(self.gains, radii, b.look_ahead_min, b.margin_nm / length_scale_nm,
                         b.sensing_range_nm / length_scale_nm)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.gains}, {self.backup})"

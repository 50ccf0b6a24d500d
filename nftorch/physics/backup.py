"""On-board backup: the saturated dipolar law with an MVP escape on ADS-B state (issue 33).

The law ``"dnf-mvp"`` (:class:`MVPBackupLaw`) is the saturated dipolar law
(:class:`~nftorch.physics.control.SaturatedDipolarNFLaw`, eq. (7)-(11)) everywhere but for the
aircraft that see a conflict. Every substep, from the positions and velocities of the aircraft
flying within ``sensing_range_nm`` of it (what ADS-B gives it), each aircraft computes BlueSky's MVP
resolution ``dv`` (:func:`~nftorch.physics.mvp.mvp_resolution`) over its conflicts: pairs whose
CPA is closer than ``r_i + r_j + margin_nm`` and whose intrusion starts within ``look_ahead_min``.
Two escapes make the push flyable (:class:`MVPBackup`), in the ownship's frame (along-track,
lateral to the left):

* **cancelled pushes turn left.** Where the pair pushes cancel (``|dv|`` below ``cancel_ratio``
  times the sum of their magnitudes ``P``, e.g. the two neighbours of an aircraft in a converging
  ring), the cancelled part ``P - |dv|`` is added to ``dv`` as a lateral push to the left: every
  squeezed aircraft turns the same way and the ring rotates instead of closing.
* **speed out of reach is flown as a turn.** The target ``v_t = u J + dv`` is moved onto the speeds
  reachable within ``turn_window_min`` at the acceleration limit (and inside the envelope): a target
  too slow keeps its along-track component and turns (to its lateral side, left if none) to reach
  the lowest such speed; a target too fast keeps its lateral component and gives up along-track
  speed. (BlueSky's MVP keeps the target's heading and clamps its speed: a push that asks for
  braking is then lost.)

An aircraft with a conflict replaces the law's commands by a move to the target::

    omega = -K_theta wrap(theta - heading(v_t))             turn towards its heading, as (7b)
    a     = (K_b + M) (|v_t| - u)                             speed towards its magnitude

and the vehicle saturates them (:func:`~nftorch.physics.dynamics.step_components`): the turn rate
at the bank limit ``g tan(phi) / u``, the speed at the envelope and its change at the acceleration
limit.

**Resume when clear** (``resume_when_clear``, BlueSky's resume-navigation test without its memory):
an aircraft without a conflict flies the default law's commands where the velocity they settle at
(heading ``theta + omega / K_theta``, speed ``forcing / damping``) is itself clear of every aircraft
it sees, flying their current velocities (the same conflict test,
:func:`~nftorch.physics.mvp.intent_conflicts`, run with the resolution's in one test); where it is
not, it holds its current velocity (``omega = 0``, ``a = 0``) for the substep. So a pair an escape has resolved does not turn back into
its conflict as soon as it is out of it: it turns back once that turn is clear, past the CPA or far
enough apart. An aircraft whose law stays clear flies the law's commands, bit for bit. With the rule
the law is ``"dnf-mvp-resume"`` (:class:`MVPResumeLaw`), the default vehicle's law
(:class:`~nftorch.simulation.ModelConfig`).

The law keeps the fused substep (it changes no method of the built-in law): the rollout asks it for
an :meth:`~MVPBackupLaw.onboard_filter` on the scenario's radii, length scale, speed envelope and
acceleration limits (:func:`nftorch.rollout.rollout`), which the substep applies to the law's output
(:func:`nftorch.physics.substep.substep`). No state is kept from one substep to the next.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch

from ..errors import ConfigError
from .control import ControlGains, ControlOutput, SaturatedDipolarNFLaw, register_control_law
from .geometry import hypot
from .mvp import Intent, MVPPairs, _consts, _scalars, candidate_pairs, mvp_components


#: the resume rule tests an aircraft whose law turns it by more than this (rad) or changes its speed by
#: more than this fraction; one whose law flies on (within it) keeps its commands untested
RESUME_TOLERANCE = 1e-3


@dataclass(frozen=True)
class MVPBackup:
    """The backup's view and rule (interface units).

    Attributes:
        look_ahead_min: ``T``: a conflict whose intrusion starts later than this is not acted on.
        margin_nm: added to ``r_i + r_j`` for the zone a conflict is detected and resolved on.
        sensing_range_nm: ADS-B reception: an aircraft sees the others within this distance.
        turn_window_min: the speeds reachable within this time at the acceleration limit (inside the
            envelope) are the target speeds; a target outside them is flown as a turn. None: off (the
            target's heading kept, its speed clamped by the vehicle; also off without an envelope).
        cancel_ratio: an aircraft whose net push is below this fraction of the sum of its pair
            pushes turns left by the cancelled part. 0: off.
        resume_when_clear: an aircraft out of conflict whose law's command would take it into one
            holds its velocity instead (module docstring; the law ``"dnf-mvp-resume"``). False (the
            default's): it flies the law.
    """

    look_ahead_min: float = 5.0
    margin_nm: float = 1.0
    sensing_range_nm: float = 40.0
    turn_window_min: float | None = 0.25
    cancel_ratio: float = 0.15
    resume_when_clear: bool = False

    def __post_init__(self) -> None:
        for name in ("look_ahead_min", "sensing_range_nm"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"MVP backup {name} must be a positive number, got {value!r}")
        for name in ("margin_nm", "cancel_ratio") + (() if self.turn_window_min is None else ("turn_window_min",)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"MVP backup {name} must be a non-negative number, got {value!r}")


class MVPFilter:
    """The backup on the substep's components (aircraft first, each ``(A, B)``): the law's output with
    the MVP escape for the aircraft in conflict (module docstring). Internal units: ``radii`` ``(A,)``
    normalised, ``look_ahead`` minutes, ``margin`` and ``sensing_range`` normalised lengths;
    ``speed_range`` the envelope ``(lo, hi)`` and ``speed_reach`` ``(A, 1)`` the speed change possible
    within the turn window (None: the envelope only), or ``speed_range`` None: no speed escape;
    ``resume_when_clear`` the resume rule (it runs with or without a conflict in the batch). The
    bounds may be floats or tensors broadcasting with ``(A, B)``. The escape is computed for the
    aircraft in conflict only (gathered, then put back into the law's commands); without any conflict
    in the batch the law's output (after the resume rule) is returned."""

    def __init__(self, gains: ControlGains, radii: torch.Tensor, look_ahead: float, margin: float,
                 sensing_range: float, speed_range: tuple[float, float] | None = None,
                 speed_reach: torch.Tensor | None = None, cancel_ratio: float = 0.0,
                 pairs: MVPPairs | None = None, resume_when_clear: bool = False):
        self.gains, self.radii = gains, radii
        self.look_ahead, self.margin, self.sensing_range = look_ahead, margin, sensing_range
        self.speed_range, self.speed_reach, self.cancel_ratio = speed_range, speed_reach, cancel_ratio
        self.pairs = pairs
        self.resume_when_clear = resume_when_clear

    def for_substeps(self, x: torch.Tensor, y: torch.Tensor, active: torch.Tensor, travel: float) -> "MVPFilter":
        """This filter for the substeps that start from the ``(A, B)`` positions ``x, y`` and ``active``
        while every aircraft moves at most ``travel`` (internal units) and none starts flying again:
        with their candidate pairs (:func:`~nftorch.physics.mvp.candidate_pairs`), listed once here
        instead of culled on every call. The same commands."""
        pairs = candidate_pairs(x, y, active, self.radii, margin=self.margin, sensing_range=self.sensing_range,
                                travel=travel)
        new = copy.copy(self)
        new.pairs = pairs
        return new

    def __call__(self, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, u: torch.Tensor,
                 cos_t: torch.Tensor, sin_t: torch.Tensor, active: torch.Tensor,
                 control: ControlOutput) -> ControlOutput:
        if self.pairs is not None and self.pairs.zone.numel() == 0:  # no pair within reach: no conflict
            return control
        g = self.gains
        n, batch = x.shape
        vx, vy = u * cos_t, u * sin_t  # (A, B)
        pairs, intent = self.pairs, None
        if self.resume_when_clear:  # the intent test of the resume rule, run with the resolution's test
            if pairs is None:
                pairs = candidate_pairs(x, y, active, self.radii, margin=self.margin,
                                        sensing_range=self.sensing_range, travel=0.0)
            speed = control.forcing / control.damping  # the speed the law's command settles at
            turn = control.omega / g.k_theta  # and the turn to the heading it settles at
            tol = _scalars(x, RESUME_TOLERANCE)[0]
            changing = (turn.abs() > tol) | ((speed - u).abs() > tol * u)  # the others fly on: nothing to test
            heading = theta + turn
            intent = Intent(speed * torch.cos(heading), speed * torch.sin(heading), changing)
        res = mvp_components(x, y, vx, vy, active, self.radii, look_ahead=self.look_ahead, margin=self.margin,
                             sensing_range=self.sensing_range, pairs=pairs, intent=intent)
        if intent is not None:  # an aircraft out of conflict whose law would turn it into one flies on
            hold = res.intent_conflict & ~res.conflict
            control = ControlOutput(torch.where(hold, control.damping * u, control.forcing), control.damping,
                                    torch.where(hold, _consts(x).zero, control.omega))
        if res.pair_i.numel() == 0:  # no conflict anywhere in the batch: the law's commands as they are
            return control
        # the escape, on the aircraft in conflict only: (C,) each, C indices into the flattened (A, B)
        c = res.conflict.view(-1).nonzero().squeeze(1)
        theta, u, cos_t, sin_t, vx, vy, dvx, dvy, total = torch.stack(
            (theta, u, cos_t, sin_t, vx, vy, res.dvx, res.dvy, res.push_total)).view(9, -1).index_select(1, c)
        aircraft = None

        def own(bound):  # a float, or a tensor broadcasting with (A, B): its value for each of the C
            nonlocal aircraft
            if not torch.is_tensor(bound):
                return bound
            if bound.dim() == 2 and bound.shape == (n, 1):  # per aircraft
                if aircraft is None:
                    aircraft = torch.div(c, batch, rounding_mode="floor")
                return bound.view(-1).index_select(0, aircraft)
            return bound.expand(n, batch).reshape(-1).index_select(0, c)

        c0 = _consts(x)
        pi, two_pi, k_theta, k_theta_pi, rate, cancel_ratio = _scalars(
            x, math.pi, 2.0 * math.pi, g.k_theta, g.k_theta * math.pi, g.k_b + g.m, self.cancel_ratio)
        if self.cancel_ratio > 0:  # the cancelled part of the pair pushes, as a push to the left
            net = hypot(dvx, dvy)
            cancelled = torch.where(net < cancel_ratio * total, total - net, c0.zero)
            dvx, dvy = dvx - cancelled * sin_t, dvy + cancelled * cos_t
        if self.speed_range is None:
            tx, ty = vx + dvx, vy + dvy  # target velocity
            target = torch.atan2(ty, tx)
            speed = hypot(tx, ty)
        else:  # the target in the ownship's frame, moved onto the reachable speeds
            lo, hi = (own(bound) for bound in self.speed_range)
            if self.speed_reach is not None:
                reach = own(self.speed_reach)
                lo, hi = (u - reach).clamp_min(lo), (u + reach).clamp_max(hi)
            along, lateral, speed = reachable_target(u + dvx * cos_t + dvy * sin_t, dvy * cos_t - dvx * sin_t, lo, hi)
            target = theta + torch.atan2(lateral, along)
        turn = torch.remainder(theta - target + pi, two_pi)  # wrap(theta - target) + pi
        omega = k_theta_pi - k_theta * turn
        forcing = rate * speed
        # the law's commands, the escape's for the C
        commands = torch.stack([t.expand(n, batch) for t in control]).view(3, -1)
        escape = torch.stack((forcing, rate.expand_as(forcing), omega))
        return ControlOutput(*commands.index_copy_(1, c, escape).view(3, n, batch).unbind(0))


def reachable_target(along: torch.Tensor, lateral: torch.Tensor, lo, hi):
    """A target velocity ``(along, lateral)`` (ownship frame) moved onto the speeds ``[lo, hi]``
    (floats or tensors broadcasting with it, ``0 < lo <= hi``): one slower than ``lo`` keeps its
    along-track component (within ``+-lo``) and turns to its lateral side (left if none) to reach
    ``lo``; one faster than ``hi`` keeps its lateral component (within ``+-hi``) and gives up
    along-track speed; one in between is unchanged. Returns ``(along, lateral, speed)``."""
    lo, hi = (b if torch.is_tensor(b) and b.dtype == along.dtype and b.device == along.device
              else torch.as_tensor(b, dtype=along.dtype, device=along.device) for b in (lo, hi))
    zero = _consts(along).zero
    speed = hypot(along, lateral)
    slow_along = torch.clamp(along, -lo, lo)
    root = _root(lo * lo - slow_along * slow_along)
    slow_lateral = torch.where(lateral < zero, -root, root)  # to its lateral side, left if none
    fast_lateral = torch.clamp(lateral, -hi, hi)
    root = _root(hi * hi - fast_lateral * fast_lateral)
    fast_along = torch.where(along < zero, -root, root)
    slow, fast = speed < lo, speed > hi
    along = torch.where(slow, slow_along, torch.where(fast, fast_along, along))
    lateral = torch.where(slow, slow_lateral, torch.where(fast, fast_lateral, lateral))
    return along, lateral, torch.clamp(speed, lo, hi)


def _root(v: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(v, 0))``, with a zero gradient where it is 0 (double where): a target's unselected
    branch then adds 0 to the gradient, not ``0 * inf``."""
    c = _consts(v)
    pos = v > c.zero
    return torch.where(pos, torch.where(pos, v, c.one).sqrt(), c.zero)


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

    def onboard_filter(self, radii: torch.Tensor, length_scale_nm: float,
                       speed_range: tuple[float, float] | None = None,
                       accel_max: torch.Tensor | None = None) -> MVPFilter:
        """The backup on a scenario's protected radii ``(A,)``, workspace radius, speed envelope
        ``(lo, hi)`` and acceleration limits ``(A, 1)`` (internal units; None: none)."""
        b = self.backup
        escape = b.turn_window_min is not None and speed_range is not None
        return MVPFilter(self.gains, radii, b.look_ahead_min, b.margin_nm / length_scale_nm,
                         b.sensing_range_nm / length_scale_nm, speed_range if escape else None,
                         accel_max * b.turn_window_min if escape and accel_max is not None else None,
                         b.cancel_ratio, resume_when_clear=b.resume_when_clear)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.gains}, {self.backup})"


@register_control_law
class MVPResumeLaw(MVPBackupLaw):
    """``"dnf-mvp"`` with the resume rule (:attr:`MVPBackup.resume_when_clear`): an aircraft out of
    conflict turns back to its goal only where that turn is clear (module docstring)."""

    name = "dnf-mvp-resume"

    def __init__(self, gains: ControlGains | None = None, backup: MVPBackup | None = None):
        super().__init__(gains, backup or MVPBackup(resume_when_clear=True))

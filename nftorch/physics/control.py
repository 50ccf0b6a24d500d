"""Control laws, paper eq. (7)-(11): navigation field -> longitudinal acceleration and turn rate.

A control law is a callable ``law(state, field, goal) -> ControlOutput`` on internal units, batched
over ``(B, A)``; the rollout hands it ``goal`` as ``(B, A, 3)``: the goal position and the desired
heading ``theta_id`` of its dipole. It is a swappable component: laws live in the registry
``CONTROL_LAWS`` and a new one is a class plus a line (:func:`register_control_law`).

The acceleration is returned split as ``a = forcing - damping * u`` so that the integrator can treat
the (possibly very stiff, near other aircraft) damping implicitly; see :mod:`nftorch.physics.dynamics`.

Built-in laws (``p_i = [cos theta_i, sin theta_i] . (q_i - q_id)``, ``sgn`` as eq. (9), ``J_i`` the
unit heading vector, ``K_z = |grad Phi_i|^2 + |q_i - q_id|^2``)::

    "dnf"            a = -u (|grad Phi . J| + M) - K_b u - sgn(p) K_u K_z
    "dnf-saturated"  a = -u (|grad Phi . J| + M) - K_b u - sgn(p) K_u tanh(K_z / l^2)
    theta_nh = atan2(sgn(p) Phi_y, sgn(p) Phi_x)                                           (11)
    omega    = -K_theta wrap(theta - theta_nh)                                            (7b)

``"dnf"`` is model.md's reconstruction of the damaged eq. (7a); ``"dnf-saturated"`` (the default)
saturates the goal-seeking term so that the speed the law settles at depends on the goal distance
only within ~``l`` of the goal and is bounded by ``K_u / (K_b + M)`` far from it: that is what lets
the MPC hold the speed envelope with reachable goals. With ``forward_only=True`` (default) ``sgn(p)``
is taken as -1 (forward flight) in both the speed term and ``theta_nh``: an aircraft that has passed
its goal turns back instead of flying backwards. ``forward_only=False`` is the printed unicycle law,
with ``p_i`` projected on the current heading (``p_axis="heading"``, the formula printed under (11))
or on the axis of the desired orientation ``theta_id`` (``p_axis="desired"``, the prose under (11):
``p_i = [cos theta_id, sin theta_id] . (q_i - q_id)``, negative while the aircraft is on the near
side of the goal's pseudo-obstacle line, whatever its heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import torch

from ..errors import ConfigError
from ..modes import PAxis, coerce_modes
from .field import FieldEval


class ControlOutput(NamedTuple):
    """``a = forcing - damping * u`` and ``omega``, each ``(B, A)``, internal units (per minute)."""

    forcing: torch.Tensor
    damping: torch.Tensor
    omega: torch.Tensor


#: the axes ``p_i`` can be projected on (:class:`ControlGains`)
P_AXES = PAxis.choices()


@dataclass(frozen=True)
class ControlGains:
    """Gains of eq. (7), internal units (lengths / workspace radius, time in minutes).

    Attributes:
        k_u: goal-seeking gain ``K_u`` (normalised length / min^2).
        k_b: speed damping ``K_b`` (1/min).
        k_theta: heading gain ``K_theta`` (1/min).
        m: cross-term bound ``M`` of eq. (8) (1/min).
        length_scale: ``l`` of the saturated law (normalised length).
        forward_only: take ``sgn(p) = -1`` always (no reversing).
        p_axis: with ``forward_only=False``, the axis ``p_i`` of eq. (9)-(11) is projected on:
            ``"heading"`` (``theta_i``, the printed formula) or ``"desired"`` (``theta_id``, the
            printed prose). Needs the goal heading: the fused rollout path passes it, and
            ``__call__`` takes it as ``goal[..., 2]``.
    """

    k_u: float = 0.18
    k_b: float = 6.0
    k_theta: float = 3.0
    m: float = 0.1
    length_scale: float = 1.0 / 3.0
    forward_only: bool = True
    p_axis: PAxis = PAxis.HEADING

    def __post_init__(self) -> None:
        coerce_modes(self, p_axis=PAxis)
        if self.p_axis != "heading" and self.forward_only:
            raise ConfigError(f"p_axis={self.p_axis!r} needs forward_only=False (forward_only fixes sgn(p) = -1)")
        for name in ("k_u", "k_b", "k_theta", "length_scale"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"control gain {name} must be a positive finite number, got {value!r}")
        if not (isinstance(self.m, (int, float)) and math.isfinite(self.m) and self.m >= 0):
            raise ConfigError(f"control gain m must be a non-negative finite number, got {self.m!r}")


class LawScalars(NamedTuple):
    """The law's constants as 0-d tensors of the loop's dtype (see :meth:`DipolarNFLaw.scalars`)."""

    degenerate: torch.Tensor  # |grad Phi|^2 below which the gradient has no direction
    damping0: torch.Tensor  # M + K_b
    pi: torch.Tensor
    two_pi: torch.Tensor
    k_theta_pi: torch.Tensor  # K_theta * pi


class DipolarNFLaw:
    """Eq. (7)-(11) with the reconstructed goal-seeking term ``-sgn(p) K_u K_z`` (model.md)."""

    name = "dnf"

    def __init__(self, gains: ControlGains | None = None):
        self.gains = gains or ControlGains()

    def goal_term(self, k_z: torch.Tensor, tape: dict | None = None) -> torch.Tensor:
        """``K_u K_z``; ``tape`` (see :meth:`components`) gets what the backward needs of it (nothing)."""
        if tape is not None:
            tape["tz"] = None
        return self.gains.k_u * k_z

    def scalars(self, dtype: torch.dtype, device=None) -> LawScalars:
        """The constants of :meth:`components` as 0-d tensors (a Python float operand costs a dtype
        conversion per operation in float32); prepare them once per rollout."""
        g = self.gains

        def t(v: float) -> torch.Tensor:
            return torch.tensor(v, dtype=dtype, device=device)

        return LawScalars(t(1e-30), t(g.m + g.k_b), t(math.pi), t(2.0 * math.pi), t(g.k_theta * math.pi))

    def components(
        self,
        theta: torch.Tensor,
        cos_theta: torch.Tensor,
        sin_theta: torch.Tensor,
        grad_x: torch.Tensor,
        grad_y: torch.Tensor,
        dx: torch.Tensor,
        dy: torch.Tensor,
        gamma: torch.Tensor,
        scalars: LawScalars | None = None,
        cos_d: torch.Tensor | None = None,
        sin_d: torch.Tensor | None = None,
        tape: dict | None = None,
        heading_x: torch.Tensor | None = None,
        heading_y: torch.Tensor | None = None,
    ) -> ControlOutput:
        """The law on components of one shape (any, e.g. ``(A, B)`` in the rollout's hot path).

        ``theta`` the heading and its cosine and sine (the unit heading ``J``), ``grad`` the field
        gradient ``grad Phi_i``, ``d = q_i - q_id`` and ``gamma = |d|^2``; ``scalars`` from
        :meth:`scalars` (made here if not given); ``cos_d, sin_d`` the desired heading ``theta_id``
        (needed by ``p_axis="desired"`` only). Same as ``__call__``. ``tape``: a dict to fill with
        the intermediates the hand-written backward needs (:class:`nftorch.physics.adjoint.Tape`; the
        built-in laws only); None computes nothing extra. ``heading_x, heading_y``: the vector whose
        direction ``theta_nh`` follows instead of ``grad`` (the field's ``heading_goal_range``), or None.
        """
        g = self.gains
        c = scalars if scalars is not None else self.scalars(theta.dtype, theta.device)
        g2 = torch.addcmul(grad_x * grad_x, grad_y, grad_y)
        hx, hy = (grad_x, grad_y) if heading_x is None else (heading_x, heading_y)  # what theta_nh follows
        if g.forward_only:  # sgn(p) = -1
            sign = None
            sx, sy = -hx, -hy
        else:
            if g.p_axis == "desired":
                if cos_d is None or sin_d is None:
                    raise ConfigError("p_axis='desired' needs the goal heading theta_id (cos_d, sin_d)")
                p = torch.addcmul(cos_d * dx, sin_d, dy)
            else:
                p = torch.addcmul(cos_theta * dx, sin_theta, dy)
            sign = torch.where(p >= 0, 1.0, -1.0).to(theta.dtype)  # sgn(p), eq. (9)
            sx, sy = sign * hx, sign * hy
        # atan2 of a zero gradient (exactly at the goal) has no direction and a NaN derivative: keep the
        # current heading there (double-where so the unused branch never sees (0, 0)).
        degenerate = g2 < c.degenerate
        at_y, at_x = torch.where(degenerate, sin_theta, sy), torch.where(degenerate, cos_theta, sx)
        theta_nh = torch.atan2(at_y, at_x)
        k_z = g2 + gamma
        pdot = torch.addcmul(grad_x * cos_theta, grad_y, sin_theta)  # grad Phi . J
        damping = pdot.abs() + c.damping0
        if tape is None:
            term = self.goal_term(k_z)
        else:
            tape.update(g2=g2, sign=sign, degenerate=degenerate, at_y=at_y, at_x=at_x, pdot=pdot)
            term = self.goal_term(k_z, tape)
        forcing = term if sign is None else -sign * term
        # omega = -K_theta wrap(theta - theta_nh), wrap(a) = ((a + pi) mod 2 pi) - pi
        turn = torch.remainder(torch.sub(theta, theta_nh).add_(c.pi), c.two_pi)
        omega = torch.add(c.k_theta_pi, turn, alpha=-g.k_theta)
        return ControlOutput(forcing, damping, omega)

    def __call__(self, state: torch.Tensor, field: FieldEval, goal: torch.Tensor) -> ControlOutput:
        """``goal``: ``(..., 2)`` positions, or ``(..., 3)`` with the desired heading ``theta_id``."""
        d = state[..., :2] - goal[..., :2]
        theta = state[..., 2]
        heading = goal[..., 2] if goal.shape[-1] > 2 else None
        return self.components(theta, torch.cos(theta), torch.sin(theta), field.grad[..., 0], field.grad[..., 1],
                               d[..., 0], d[..., 1], (d * d).sum(-1), None,
                               None if heading is None else torch.cos(heading),
                               None if heading is None else torch.sin(heading))

    def cruise_speed(self) -> float:
        """Upper bound of the settled speed far from the goal (normalised / min), or inf."""
        return math.inf

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.gains})"


class SaturatedDipolarNFLaw(DipolarNFLaw):
    """Eq. (7) with the goal-seeking term saturated: ``-sgn(p) K_u tanh(K_z / l^2)``."""

    name = "dnf-saturated"

    def goal_term(self, k_z: torch.Tensor, tape: dict | None = None) -> torch.Tensor:
        """``K_u tanh(K_z / l^2)``; ``tape`` (see :meth:`components`) gets the ``tanh``."""
        tz = torch.tanh(k_z / self.gains.length_scale**2)
        if tape is not None:
            tape["tz"] = tz
        return self.gains.k_u * tz

    def cruise_speed(self) -> float:
        return self.gains.k_u / (self.gains.k_b + self.gains.m)


#: with a filed speed, each aircraft's goal-seeking forcing is scaled so that its law's cruise bound
#: is this many times the filed speed: the law's settled speed alone (85-91 % of the bound over the goal
#: domain's 20-150 nm) then stays above the filed speed, where :func:`hold_filed_speed` caps it
FILED_HEADROOM = 1.25


def hold_filed_speed(control: ControlOutput, scale: torch.Tensor, filed: torch.Tensor) -> ControlOutput:
    """The law's commands holding each aircraft's filed speed ``filed`` (broadcasting with them, e.g.
    ``(A, 1)``): the forcing scaled by ``scale`` (``FILED_HEADROOM * filed / cruise bound``) and capped
    at ``damping * filed``. With ``a = F - c u`` and the implicit update ``u+ = (u + dt F) / (1 + dt c)``,
    ``F <= c u_f`` keeps a speed at or below ``u_f`` there (and brings one above it down); it equals
    ``u_f`` wherever the scaled law alone would fly faster, which is everywhere but where the field's
    damping brakes it (near other aircraft)."""
    return control._replace(forcing=torch.minimum(control.forcing * scale, control.damping * filed))


ControlLaw = Callable[[torch.Tensor, FieldEval, torch.Tensor], ControlOutput]

CONTROL_LAWS: dict[str, type[DipolarNFLaw]] = {}


def register_control_law(cls):
    """Class decorator / function adding a law class to :data:`CONTROL_LAWS` under ``cls.name``."""
    CONTROL_LAWS[cls.name] = cls
    return cls


register_control_law(DipolarNFLaw)
register_control_law(SaturatedDipolarNFLaw)


def make_control_law(name: str, gains: ControlGains | None = None) -> DipolarNFLaw:
    """Build a registered control law by name."""
    try:
        cls = CONTROL_LAWS[name]
    except KeyError:
        raise ConfigError(f"unknown control law {name!r}; known: {sorted(CONTROL_LAWS)}") from None
    return cls(gains)

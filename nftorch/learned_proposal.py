"""A learned proposal ``g(Theta | context)``: a small permutation-equivariant network over aircraft.

The planner's decision variable is ``z`` ``(A, N, 2)`` in the unit cube (see :mod:`nftorch.goals`).
This module defines a proper density over it, conditioned on the planning context:

* **Features, in each aircraft's own frame** (heading ``theta_i`` along +x; lengths in nm / 100,
  speeds in kt): own = distance, bearing and arrival heading of the destination relative to the
  heading, speed, radius, distance to the workspace edge and bearing of the workspace centre;
  pair ``(i, j)`` = relative position, distance, relative heading, relative velocity, closest point
  of approach (time, distance), bearing and distance of ``j``'s destination, ``r_i + r_j``.
* **Network** (:class:`ProposalNet`): an MLP encoder of the own features; an MLP over every pair
  ``(i, j)`` (own embedding of ``i`` included), pooled over the neighbours ``j`` that are flying by
  multi-head attention and by a max (both permutation invariant, masked); a head MLP outputs, per
  aircraft, a ``K``-component mixture of diagonal logistic distributions over ``u = logit(z)`` in
  ``R^(2N)``. The same weights serve every aircraft and any aircraft count.
* **Density**: ``z = sigmoid(u)``, so per aircraft ``log g_i(z_i) = log p(u_i) - sum log(z (1 - z))``
  (the exact Jacobian). A logistic with location 0 and scale 1 maps to the uniform density; the
  head is initialised there, so an untrained net is (close to) the uniform proposal. Aircraft are
  independent given the context, ``g(z) = prod_i g_i(z_i)``; an inactive (arrived) aircraft's ``z``
  is irrelevant to the planner: it is drawn uniformly and contributes log-density 0, so ``g``
  stays a proper density on ``[0, 1]^(A N 2)``. Sampled ``z`` is clipped to ``[EPS, 1 - EPS]``
  and its ``log g`` is evaluated at the returned point, so ``sample`` and ``log_prob`` agree exactly.

:class:`LearnedProposal` wraps a trained net in the :class:`~nftorch.proposals.Proposal` protocol.
A checkpoint is one of two kinds (``meta["kernel"]``), and :func:`load_proposal` (the ``.pt`` loader
of ``MPCConfig(search=SearchConfig(proposal="checkpoints/proposal.pt"))``) builds it:

* ``local`` (the default planner's, ``train_proposal.py --preset default``):
  :class:`LearnedLocalProposal`, the default's local search (anchors, which aircraft are redrawn,
  rounds, repair) with the *redraw kernel* learned: a redrawn aircraft's plan is drawn from the
  net's mixture for it, or with probability ``local_weight`` from the local proposal's own kernel.
  The net is trained on the plans the default resolver chose for the aircraft it redrew.
* ``full`` (issue 5's, the paper planner's): the net's density of all of ``z`` mixed with the
  uniform proposal (:class:`LearnedMixture`, a :class:`~nftorch.proposals.DefensiveMixture`).

A checkpoint names the planner it was trained for (``meta["planner"]``: preset, the digest of
:func:`planner_signature`, the signature) and its goal domain (``meta["domain"]``); the proposal's
``check_config(config)`` (:func:`check_planner`, called by ``make_proposal(spec, config)``) refuses
any other planner or domain with one :class:`~nftorch.errors.ConfigError` line. A checkpoint without
``meta["planner"]`` (written before issue 34) is the paper planner's. Checkpoint layout
(:func:`save_checkpoint`)::

    {"format": "nftorch-proposal", "version": 1, "config": {ProposalNetConfig fields},
     "state_dict": {name: tensor}, "meta": {free-form: str/int/float/list/dict only}}
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from .atomic import atomic_write_bytes
from .errors import CheckpointError, ConfigError
from .proposals import DefensiveMixture, LocalProposal, PlanContext, register_proposal_loader
from .units import kt_to_nm_per_min, nm_per_min_to_kt

#: sampled z are clipped to [EPS, 1 - EPS] (representable in float32 away from 0 and 1)
EPS = 1e-6
#: feature scales: lengths in units of NM_SCALE nm, speeds relative to KT_REF kt, times in T_SCALE min
NM_SCALE = 100.0
KT_REF = 450.0
KT_SCALE = 50.0
T_SCALE = 30.0
OWN_FEATURES = 11
PAIR_FEATURES = 17
CHECKPOINT_FORMAT = "nftorch-proposal"
CHECKPOINT_VERSION = 1
DEFAULT_UNIFORM_WEIGHT = 0.2
#: the share of the local proposal's own kernel in a learned redraw kernel (``meta["local_weight"]``
#: overrides it)
DEFAULT_LOCAL_WEIGHT = 0.5
#: ``meta["kernel"]``: what the network models. ``full``: the density of the whole ``z``, used in a
#: :class:`DefensiveMixture` with the uniform proposal (the paper planner's; checkpoints without the
#: key). ``local``: the redraw kernel of the local proposal (:class:`LearnedLocalProposal`, the
#: default planner's).
KERNELS = ("full", "local")
#: settings a checkpoint's planner may differ in and still be the same planner (budget, seed,
#: precision, among them the float64 check of cleared plans, the warm start, refinement of the
#: sampled plans, the notice of entries, which says whom a step plans for and not how; the goal domain
#: is checked on its own, the horizon by the network's shape);
#: everything else of ``MPCConfig.to_dict()`` is the planner's signature
PLANNER_FREE = ("seed", "max_minutes", "dtype", "domain", "refine", "horizon", "announce_min")
SEARCH_FREE = ("samples", "proposal", "rounds", "warm_start", "verify", "escalate_rounds", "escalate_size")
_LOG_S_RANGE = (-6.0, 1.5)
_MU_MAX = 8.0


@dataclass(frozen=True)
class ProposalNetConfig:
    """Architecture of :class:`ProposalNet`.

    Attributes:
        horizon: ``N`` segments of the plans it models (output dimension ``2 N`` per aircraft).
        components: ``K`` mixture components per aircraft.
        hidden: width of every hidden layer and embedding.
        heads: attention heads of the neighbour pooling (must divide ``hidden``).
    """

    horizon: int = 6
    components: int = 4
    hidden: int = 64
    heads: int = 4

    def __post_init__(self) -> None:
        for name in ("horizon", "components", "hidden", "heads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"proposal net {name} must be a positive integer, got {v!r}")
        if self.horizon > 50:
            raise ConfigError(f"proposal net horizon must be at most 50, got {self.horizon}")
        if self.hidden % self.heads:
            raise ConfigError(f"proposal net heads ({self.heads}) must divide hidden ({self.hidden})")

    @property
    def dim(self) -> int:
        """``2 N``, the per-aircraft dimension of ``z``."""
        return 2 * self.horizon


class Mixture(NamedTuple):
    """Per-aircraft logistic mixtures over ``u = logit(z)``: ``logits`` ``(..., A, K)`` (mixture
    weights, unnormalised), ``mu`` and ``log_s`` ``(..., A, K, D)`` (location, log scale)."""

    logits: torch.Tensor
    mu: torch.Tensor
    log_s: torch.Tensor

    def double(self) -> "Mixture":
        return Mixture(self.logits.double(), self.mu.double(), self.log_s.double())


# ------------------------------------------------------------------------------------ features
def _rotate(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """``v`` ``(..., 2)`` rotated by ``-theta`` (into the frame whose +x is ``theta``)."""
    x, y = v[..., 0], v[..., 1]
    return torch.stack((cos * x + sin * y, -sin * x + cos * y), -1)


def features(
    state: torch.Tensor,
    active: torch.Tensor,
    destinations: torch.Tensor,
    radii: torch.Tensor,
    length_scale_nm: torch.Tensor | float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Own and pair features in each aircraft's frame.

    Args:
        state: ``(B, A, 4)`` internal states ``[x, y, theta, u]`` (lengths / R, speed R / min).
        active: ``(B, A)`` bool, aircraft flying (padding rows must be False).
        destinations: ``(B, A, 3)`` internal ``[x, y, theta_d]``.
        radii: ``(B, A)`` internal protected radii.
        length_scale_nm: ``R``, a float or ``(B,)``.

    Returns:
        own ``(B, A, OWN_FEATURES)``, pair ``(B, A, A, PAIR_FEATURES)`` (row ``i``, column ``j``:
        ``j`` seen from ``i``) and mask ``(B, A, A)`` (``j`` flying, ``j != i``).
    """
    R = torch.as_tensor(length_scale_nm, dtype=state.dtype, device=state.device).reshape(-1, 1)
    pos = state[..., :2] * R.unsqueeze(-1)  # nm
    theta = state[..., 2]
    speed = nm_per_min_to_kt(state[..., 3] * R)  # kt
    cos, sin = torch.cos(theta), torch.sin(theta)
    dest = destinations[..., :2] * R.unsqueeze(-1)
    r_nm = radii * R

    to_dest = _rotate(dest - pos, cos, sin)
    d_dest = torch.linalg.vector_norm(to_dest, dim=-1)
    b_dest = torch.atan2(to_dest[..., 1], to_dest[..., 0])
    dh = destinations[..., 2] - theta
    to_centre = _rotate(-pos, cos, sin)
    b_centre = torch.atan2(to_centre[..., 1], to_centre[..., 0])
    edge = R - torch.linalg.vector_norm(pos, dim=-1) - r_nm
    own = torch.stack((
        d_dest / NM_SCALE, torch.log1p(d_dest / 20.0), torch.cos(b_dest), torch.sin(b_dest),
        torch.cos(dh), torch.sin(dh), (speed - KT_REF) / KT_SCALE, r_nm / 10.0, edge / NM_SCALE,
        torch.cos(b_centre), torch.sin(b_centre),
    ), -1)

    ci, si = cos.unsqueeze(-1), sin.unsqueeze(-1)  # (B, A, 1): frame of i, broadcast over j
    vel = torch.stack((speed * cos, speed * sin), -1)  # kt
    rel_p = _rotate(pos.unsqueeze(1) - pos.unsqueeze(2), ci, si)  # [b, i, j] = j - i in i's frame
    rel_v = kt_to_nm_per_min(_rotate(vel.unsqueeze(1) - vel.unsqueeze(2), ci, si))  # nm / min
    dist = torch.linalg.vector_norm(rel_p, dim=-1)
    vv = (rel_v * rel_v).sum(-1)
    t_cpa = (-(rel_p * rel_v).sum(-1) / vv.clamp_min(1e-9)).clamp(0.0, T_SCALE)
    d_cpa = torch.linalg.vector_norm(rel_p + rel_v * t_cpa.unsqueeze(-1), dim=-1)
    dtheta = theta.unsqueeze(1) - theta.unsqueeze(2)
    j_dest = _rotate(dest.unsqueeze(1) - pos.unsqueeze(2), ci, si)  # j's destination seen from i
    j_dest_d = torch.linalg.vector_norm(j_dest, dim=-1)
    b_jdest = torch.atan2(j_dest[..., 1], j_dest[..., 0])
    sep = r_nm.unsqueeze(1) + r_nm.unsqueeze(2)
    shape = dist.shape
    pair = torch.stack((
        rel_p[..., 0] / NM_SCALE, rel_p[..., 1] / NM_SCALE, dist / NM_SCALE, torch.log1p(dist / 10.0),
        torch.cos(dtheta), torch.sin(dtheta), nm_per_min_to_kt(rel_v[..., 0]) / KT_REF, nm_per_min_to_kt(rel_v[..., 1]) / KT_REF,
        (speed.unsqueeze(1).expand(shape) - KT_REF) / KT_SCALE, t_cpa / T_SCALE, d_cpa / NM_SCALE,
        torch.log1p(d_cpa / 10.0), torch.cos(b_jdest), torch.sin(b_jdest), j_dest_d / NM_SCALE,
        torch.log1p(j_dest_d / 20.0), sep / 10.0,
    ), -1)
    n = state.shape[1]
    eye = torch.eye(n, dtype=torch.bool, device=state.device)
    mask = active.unsqueeze(1) & ~eye  # [b, i, j]: j is flying and j != i
    return own, pair, mask


# ------------------------------------------------------------------------------------ network
def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


class ProposalNet(nn.Module):
    """Per-aircraft logistic mixtures over ``logit(z)`` from the context (see the module docstring)."""

    def __init__(self, config: ProposalNetConfig | None = None):
        super().__init__()
        self.config = config = config or ProposalNetConfig()
        h, k, d = config.hidden, config.components, config.dim
        self.own = _mlp([OWN_FEATURES, h, h])
        self.pair = _mlp([PAIR_FEATURES + h, h, h])
        self.attn = nn.Linear(h, config.heads)
        self.head = _mlp([3 * h, h, h, k * (1 + 2 * d)])
        last = self.head[-1]
        with torch.no_grad():  # start at (almost) the uniform proposal: mu = 0, log s = 0
            last.weight.mul_(0.01)
            last.bias.zero_()

    def forward(
        self,
        state: torch.Tensor,
        active: torch.Tensor,
        destinations: torch.Tensor,
        radii: torch.Tensor,
        length_scale_nm: torch.Tensor | float,
    ) -> Mixture:
        """Mixture parameters ``(B, A, K[, D])`` for a batch of contexts (shapes as :func:`features`)."""
        cfg = self.config
        own, pair, mask = features(state, active, destinations, radii, length_scale_nm)
        dtype = self.attn.weight.dtype
        own, pair = own.to(dtype), pair.to(dtype)
        h_own = self.own(own)  # (B, A, H)
        b, a, _ = h_own.shape
        e = self.pair(torch.cat((pair, h_own.unsqueeze(2).expand(b, a, a, -1)), -1))  # (B, A, A, H)
        m = mask.unsqueeze(-1)
        logits = self.attn(e).masked_fill(~m, -1e4)  # (B, A, A, heads); masked -> weight exactly 0
        w = torch.softmax(logits, dim=2) * m  # no neighbour: all weights 0
        heads = cfg.heads
        v = e.reshape(b, a, a, heads, cfg.hidden // heads)
        attended = (w.unsqueeze(-1) * v).sum(2).reshape(b, a, cfg.hidden)
        any_n = mask.any(-1, keepdim=True)
        maxed = torch.where(any_n, e.masked_fill(~m, -1e4).max(2).values, torch.zeros_like(h_own))
        out = self.head(torch.cat((h_own, attended, maxed), -1))
        k, d = cfg.components, cfg.dim
        mix_logits = out[..., :k]
        mu = _MU_MAX * torch.tanh(out[..., k: k + k * d].reshape(b, a, k, d) / _MU_MAX)
        lo, hi = _LOG_S_RANGE
        raw = out[..., k + k * d:].reshape(b, a, k, d)
        log_s = lo + (hi - lo) * torch.sigmoid(raw + math.log(-lo / hi))  # raw = 0 -> log s = 0
        return Mixture(mix_logits, mu, log_s)


def mixture_log_prob(mix: Mixture, z: torch.Tensor) -> torch.Tensor:
    """Per-aircraft log-density of ``z`` ``(..., A, D)`` in ``(0, 1)`` under ``mix`` ``(A, K[, D])``
    (broadcast over the leading dims): ``(..., A)``, with the Jacobian of ``z = sigmoid(u)``."""
    u = torch.logit(z)
    x = (u.unsqueeze(-2) - mix.mu) * torch.exp(-mix.log_s)  # (..., A, K, D)
    log_pdf = -x - mix.log_s - 2.0 * nn.functional.softplus(-x)  # logistic log-density
    log_pk = torch.log_softmax(mix.logits, -1) + log_pdf.sum(-1)
    jac = -(torch.log(z) + torch.log1p(-z)).sum(-1)
    return torch.logsumexp(log_pk, -1) + jac


def mixture_sample(mix: Mixture, n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` draws ``z`` ``(n, A, D)`` in ``[EPS, 1 - EPS]`` from ``mix`` ``(A, K[, D])``."""
    d = mix.mu.shape[-1]
    if n == 0:
        return mix.mu.new_empty((0,) + tuple(mix.mu.shape[:-2]) + (d,), dtype=torch.float64)
    probs = torch.softmax(mix.logits.double(), -1)  # (A, K)
    comp = torch.multinomial(probs, n, replacement=True, generator=generator).T  # (n, A)
    idx = comp.unsqueeze(-1).unsqueeze(-1).expand(-1, -1, 1, d)
    mu = torch.gather(mix.mu.double().expand(n, -1, -1, -1), 2, idx).squeeze(2)  # (n, A, D)
    log_s = torch.gather(mix.log_s.double().expand(n, -1, -1, -1), 2, idx).squeeze(2)
    uni = torch.rand(mu.shape, generator=generator, dtype=torch.float64).clamp(1e-12, 1.0 - 1e-12)
    u = mu + torch.exp(log_s) * torch.logit(uni)
    return torch.sigmoid(u).clamp(EPS, 1.0 - EPS)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ------------------------------------------------------------------------------------ proposal
class LearnedProposal:
    """The :class:`~nftorch.proposals.Proposal` protocol around a :class:`ProposalNet`.

    ``sample``/``log_prob`` run under inference mode, draw only from the given generator and are
    batched over the ``n`` candidates (one network evaluation per call).
    """

    def __init__(self, net: ProposalNet, source: str | None = None):
        self.net = net.eval()
        self.config = net.config
        self.source = source
        self.name = f"learned:{source}" if source else "learned"

    def _check(self, context: PlanContext) -> None:
        if context.horizon != self.config.horizon:
            where = f"{self.source}: " if self.source else ""
            raise CheckpointError(
                f"{where}proposal trained for horizon N={self.config.horizon}, but the planner uses "
                f"N={context.horizon}; retrain with --horizon {context.horizon}")

    def mixture(self, context: PlanContext) -> Mixture:
        """Per-aircraft mixtures ``(A, K[, D])`` of ``context`` (float64)."""
        self._check(context)
        with torch.inference_mode():
            mix = self.net(context.state.unsqueeze(0), context.active.unsqueeze(0),
                           context.destinations.unsqueeze(0), context.radii.unsqueeze(0), context.length_scale_nm)
        return Mixture(*(t[0] for t in mix)).double()

    def _log_prob(self, mix: Mixture, active: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``(n,)`` sum over active aircraft of per-aircraft log-densities (inactive: 0)."""
        zz = z.double().flatten(-2)  # (n, A, D)
        inside = ((zz >= 0) & (zz <= 1)).all(-1)  # (n, A)
        per = mixture_log_prob(mix, zz.clamp(EPS, 1.0 - EPS))
        per = torch.where(inside, per, torch.full_like(per, -math.inf))
        inactive_ok = torch.where(inside, torch.zeros_like(per), torch.full_like(per, -math.inf))
        return torch.where(active.unsqueeze(0), per, inactive_ok).sum(-1)

    def sample(self, context: PlanContext, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``z`` ``(n, A, N, 2)`` and ``log g`` ``(n,)`` (in the context's dtype)."""
        with torch.inference_mode():
            mix = self.mixture(context)
            a, n_seg = context.state.shape[0], context.horizon
            z = mixture_sample(mix, n, generator)  # (n, A, D)
            uni = torch.rand(z.shape, generator=generator, dtype=torch.float64)
            z = torch.where(context.active.unsqueeze(0).unsqueeze(-1), z, uni)
            z = z.to(context.state.dtype).reshape(n, a, n_seg, 2)
            return z, self._log_prob(mix, context.active, z).to(context.state.dtype)

    def log_prob(self, context: PlanContext, z: torch.Tensor) -> torch.Tensor:
        """``log g(z)`` ``(n,)`` of candidates ``z`` ``(n, A, N, 2)``."""
        with torch.inference_mode():
            return self._log_prob(self.mixture(context), context.active, z).to(z.dtype)

    def per_aircraft_log_prob(self, context: PlanContext, z: torch.Tensor) -> torch.Tensor:
        """``(n, A)`` log-densities of each aircraft's ``z_i`` (0 for inactive aircraft)."""
        with torch.inference_mode():
            mix = self.mixture(context)
            zz = z.double().flatten(-2).clamp(EPS, 1.0 - EPS)
            per = mixture_log_prob(mix, zz)
            return torch.where(context.active.unsqueeze(0), per, torch.zeros_like(per))


class LearnedLocalProposal(LocalProposal):
    """The local proposal with a learned redraw kernel: the default planner's search, unchanged but
    for where a redrawn aircraft's plan comes from.

    Each candidate starts from the anchors and redraws the same aircraft as
    :class:`~nftorch.proposals.LocalProposal` (``p_involved``, ``p_other``, at least one involved
    aircraft); a redrawn plan of a flying aircraft is, with probability ``1 - local_weight``, a draw
    from the network's mixture for that aircraft conditioned on the step's state, and else the local
    proposal's own kernel around its anchor (a Gaussian step of 0.05 or 0.15, or uniform), so every
    plan the local proposal can draw it draws too (with at least ``local_weight`` of its
    probability). The network is evaluated once per state: the later search rounds (anchored at the
    best candidates so far) reuse the mixture of the step's first round. :meth:`single_redraw` is the
    same kernel for the min-conflict repair's draw (one conflicting aircraft redrawn per candidate).
    Like the local proposal it has no density (``log g = 0``): it is for ``select="candidate"``.

    Args:
        net: the trained :class:`ProposalNet`.
        local_weight: share of the local kernel in a redraw, in ``[0, 1]`` (1: the local proposal).
        p_involved, p_other: as :class:`~nftorch.proposals.LocalProposal`.
        source: the checkpoint path (for names and messages); meta: the checkpoint's metadata
            (:meth:`check_config` reads its planner and goal domain).
    """

    needs_anchors = True

    def __init__(self, net: ProposalNet, local_weight: float = DEFAULT_LOCAL_WEIGHT, p_involved: float = 0.2,
                 p_other: float = 0.02, source: str | None = None, meta: dict[str, Any] | None = None,
                 _learned: "LearnedProposal | None" = None):
        super().__init__(p_involved, p_other)
        if isinstance(local_weight, bool) or not isinstance(local_weight, (int, float)) \
                or not 0.0 <= local_weight <= 1.0:
            raise ConfigError(f"local_weight must be in [0, 1], got {local_weight!r}")
        self.learned = _learned or LearnedProposal(net, source=source)
        self.local_weight = float(local_weight)
        self.source, self.meta = source, dict(meta or {})
        self.name = f"local+learned:{source}" if source else "local+learned"

    def single_redraw(self) -> "LearnedLocalProposal":
        """This kernel with only the forced redraw (``p_involved = p_other = 0``): the min-conflict
        repair's draw, one of the context's involved aircraft redrawn per candidate."""
        return LearnedLocalProposal(self.learned.net, self.local_weight, 0.0, 0.0, self.source, self.meta,
                                    _learned=self.learned)

    def check_config(self, config) -> None:
        """ConfigError (one line) unless ``config`` is the planner and goal domain it was trained for."""
        check_planner(self.meta, config, self.source)

    def mixture(self, context: PlanContext) -> Mixture:
        """The network's per-aircraft mixtures for ``context``'s state (cached for the last state)."""
        cache = getattr(self.learned, "_last", None)
        key = (context.state, context.active, context.destinations, context.radii)
        if cache is not None and all(a.shape == b.shape and torch.equal(a, b) for a, b in zip(cache[0], key)) \
                and cache[1] == context.length_scale_nm:
            return cache[2]
        mix = self.learned.mixture(context)
        self.learned._last = (tuple(t.clone() for t in key), context.length_scale_nm, mix)
        return mix

    def redraw_kernel(self, context: PlanContext, z: torch.Tensor, redraw: torch.Tensor,
                      generator: torch.Generator) -> torch.Tensor:
        local = super().redraw_kernel(context, z, redraw, generator)
        if self.local_weight >= 1.0:
            return local
        n, a = z.shape[:2]
        use = torch.rand(n, a, generator=generator, dtype=torch.float64) >= self.local_weight
        use &= redraw.cpu() & context.active.cpu().unsqueeze(0)
        rows = use.nonzero()  # (R, 2): candidate, aircraft
        if rows.shape[0] == 0:
            return local
        mix = self.mixture(context)
        drawn = _sample_rows(mix, rows[:, 1], generator).to(z.dtype).to(z.device)  # (R, 2N)
        out = local.clone()
        out[rows[:, 0].to(z.device), rows[:, 1].to(z.device)] = drawn.reshape(-1, *z.shape[2:])
        return out


def _sample_rows(mix: Mixture, aircraft: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """One draw ``z`` ``(R, D)`` in ``[EPS, 1 - EPS]`` from the mixture of each of ``aircraft`` ``(R,)``."""
    probs = torch.softmax(mix.logits.double()[aircraft], -1)  # (R, K)
    comp = torch.multinomial(probs, 1, generator=generator).squeeze(-1)
    mu = mix.mu.double()[aircraft, comp]  # (R, D)
    log_s = mix.log_s.double()[aircraft, comp]
    uni = torch.rand(mu.shape, generator=generator, dtype=torch.float64).clamp(1e-12, 1.0 - 1e-12)
    return torch.sigmoid(mu + torch.exp(log_s) * torch.logit(uni)).clamp(EPS, 1.0 - EPS)


class LearnedMixture(DefensiveMixture):
    """A ``full`` checkpoint's :class:`LearnedProposal` in the defensive mixture with the uniform
    proposal, knowing the planner it was trained for (:meth:`check_config`)."""

    def __init__(self, base: "LearnedProposal", uniform_weight: float, meta: dict[str, Any] | None = None):
        super().__init__(base, uniform_weight)
        self.source, self.meta = base.source, dict(meta or {})

    def check_config(self, config) -> None:
        """ConfigError (one line) unless ``config`` is the planner and goal domain it was trained for."""
        check_planner(self.meta, config, self.source)


# ------------------------------------------------------------------------------- planner identity
def planner_signature(config) -> dict[str, Any]:
    """What makes ``config`` (an :class:`~nftorch.planner.MPCConfig`) the planner a proposal was
    trained on: its ``to_dict()`` without :data:`PLANNER_FREE` and the search's
    :data:`SEARCH_FREE` (budget, seed, precision; the goal domain is checked apart)."""
    d = config.to_dict()
    for k in PLANNER_FREE:
        d.pop(k, None)
    d["search"] = {k: v for k, v in d["search"].items() if k not in SEARCH_FREE}
    return _json(d)


def _json(obj: Any) -> Any:
    """``obj`` as JSON reads it back (tuples as lists), so stored and computed values compare."""
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def planner_digest(config) -> str:
    """12 hex digits naming :func:`planner_signature` (sha256 of its sorted JSON)."""
    return _digest(planner_signature(config))


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def planner_meta(config, preset: str) -> dict[str, Any]:
    """A checkpoint's ``meta["planner"]``: the preset's name, the digest and the signature itself."""
    return {"preset": str(preset), "digest": planner_digest(config), "signature": planner_signature(config)}


def legacy_planner(meta: dict[str, Any]) -> dict[str, Any]:
    """The planner of a checkpoint written before ``meta["planner"]`` existed: the paper planner
    (uniform proposal, Table 2's chain) with its cost and horizon (``meta["cost"]``, ``meta["horizon"]``)."""
    from .planner.config import MPCConfig

    cfg = MPCConfig.paper(cost=str(meta.get("cost", "distance")), horizon=int(meta.get("horizon", 6)))
    return planner_meta(cfg, "paper")


def _as_today(signature: Any) -> dict[str, Any] | None:
    """A stored planner signature read by today's :meth:`MPCConfig.from_dict` (settings added since
    take the value a file written before them reads as), as a signature again; None if it does not
    read (a retired setting)."""
    from .planner.config import MPCConfig

    if not isinstance(signature, dict):
        return None
    try:
        return planner_signature(MPCConfig.from_dict(signature))
    except (ConfigError, TypeError, ValueError):
        return None


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def check_planner(meta: dict[str, Any], config, source: str | None = None) -> None:
    """ConfigError, one line, unless ``config`` has the planner signature and the goal domain of the
    checkpoint metadata ``meta`` (a checkpoint without ``meta["planner"]`` is the paper planner's,
    :func:`legacy_planner`). The stored signature is read as today's config (:func:`_as_today`), so a
    setting added since the training, at the value the planner had before it, is the same planner;
    the digest decides when the signature does not read."""
    where = f"{source}: " if source else ""
    planner = meta.get("planner") if isinstance(meta.get("planner"), dict) else legacy_planner(meta)
    preset = planner.get("preset", "?")
    theirs_sig = _as_today(planner.get("signature"))
    same = theirs_sig == planner_signature(config) if theirs_sig is not None \
        else planner.get("digest") == planner_digest(config)
    if not same:
        theirs, ours = _flat(theirs_sig or planner.get("signature", {})), _flat(planner_signature(config))
        diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k, "<absent>") != ours.get(k, "<absent>"))
        shown = ", ".join(f"{k} {theirs.get(k, '<absent>')!r} vs {ours.get(k, '<absent>')!r}" for k in diff[:3])
        more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
        raise ConfigError(f"{where}proposal trained for the {preset} planner ({planner.get('digest')}), not this "
                          f"one ({planner_digest(config)}; differs in {shown or 'its version'}{more}): retrain with "
                          f"experiments/train_proposal.py for this planner or plan with the {preset} planner")
    domain = _json(config.to_dict()["domain"])
    trained = meta.get("domain")
    if "planner" not in meta:  # written before the planner was named: the paper planner's domain
        if not isinstance(trained, dict):
            from .planner.config import MPCConfig

            trained = MPCConfig.paper().to_dict()["domain"]
        elif "extend" not in trained:
            trained = {**trained, "extend": False}  # written before the extend rule: the domain without it
    trained = _json(trained)
    if trained != domain:
        raise ConfigError(f"{where}proposal trained on the goal domain {trained}, this planner's is {domain}: "
                          f"retrain with experiments/train_proposal.py for this domain")


# ---------------------------------------------------------------------------------- checkpoints
def checkpoint_dict(net: ProposalNet, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """What :func:`save_checkpoint` writes (plain containers and tensors only)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": asdict(net.config),
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "meta": dict(meta or {}),
    }


def save_checkpoint(path: str | os.PathLike, net: ProposalNet, meta: dict[str, Any] | None = None) -> Path:
    """Write ``net`` (state dict + config + ``meta``) atomically; loadable with ``weights_only=True``."""
    buf = io.BytesIO()
    torch.save(checkpoint_dict(net, meta), buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_net(path: str | os.PathLike, horizon: int | None = None) -> tuple[ProposalNet, dict[str, Any]]:
    """Read a checkpoint with ``torch.load(weights_only=True)``: ``(net, meta)``.

    Raises:
        CheckpointError: naming ``path``, if the file is missing, unreadable, not an nftorch
            proposal checkpoint, of another version, has an invalid config or weights that do not
            fit it, or (``horizon`` given) was trained for another horizon.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: proposal checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # zip/pickle/EOF/unsafe-global errors all mean "not a usable file"
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: corrupt or unsafe checkpoint (torch.load weights_only=True failed: "
                              f"{msg[:200]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{path}: not an nftorch proposal checkpoint (format {got!r:.60})")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ckpt.get('version')!r:.20} is not supported "
                              f"(expected {CHECKPOINT_VERSION})")
    raw = ckpt.get("config")
    names = {f.name for f in fields(ProposalNetConfig)}
    if not isinstance(raw, dict) or set(raw) - names:
        raise CheckpointError(f"{path}: bad config {raw!r:.120} (allowed keys: {sorted(names)})")
    try:
        config = ProposalNetConfig(**raw)
    except ConfigError as exc:
        raise CheckpointError(f"{path}: bad config: {exc}") from None
    state = ckpt.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: state_dict missing or not a dict of tensors")
    net = ProposalNet(config)
    expected = net.state_dict()
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not match the config {raw}: missing {missing[:4]}, "
                              f"unexpected {unexpected[:4]}")
    for k, v in expected.items():
        if state[k].shape != v.shape:
            raise CheckpointError(f"{path}: weight {k!r} has shape {tuple(state[k].shape)}, the config {raw} "
                                  f"needs {tuple(v.shape)}")
        if not torch.isfinite(state[k]).all():
            raise CheckpointError(f"{path}: weight {k!r} has non-finite values")
    net.load_state_dict({k: v.to(expected[k].dtype) for k, v in state.items()})
    if horizon is not None and horizon != config.horizon:
        raise CheckpointError(f"{path}: proposal trained for horizon N={config.horizon}, the planner uses N={horizon}")
    meta = ckpt.get("meta") if isinstance(ckpt.get("meta"), dict) else {}
    return net.eval(), meta


def load_proposal(
    path: str | os.PathLike, uniform_weight: float | None = None, horizon: int | None = None,
    local_weight: float | None = None,
) -> "LearnedMixture | LearnedLocalProposal":
    """The checkpoint's proposal, by ``meta["kernel"]`` (:data:`KERNELS`):

    * ``local``: :class:`LearnedLocalProposal`, the default planner's search with the learned redraw
      kernel; ``local_weight`` (default ``meta["local_weight"]``, else :data:`DEFAULT_LOCAL_WEIGHT`)
      is the local kernel's share of a redraw;
    * ``full`` (and checkpoints without the key): :class:`LearnedMixture`, the net's density of all
      of ``z`` mixed with the uniform proposal, ``g = (1 - w) g_net + w`` with ``w = uniform_weight``
      (default ``meta["uniform_weight"]``, else :data:`DEFAULT_UNIFORM_WEIGHT`).

    Either has ``check_config(config)``, which refuses a planner or goal domain the checkpoint was
    not trained for (:func:`check_planner`).
    """
    net, meta = load_net(path, horizon)
    kernel = meta.get("kernel", "full")
    if kernel not in KERNELS:
        raise CheckpointError(f"{path}: meta kernel {kernel!r:.40} is not one of {list(KERNELS)}")

    def weight(given, key, default):
        value = meta.get(key, default) if given is None else given
        if given is None and (isinstance(value, bool) or not isinstance(value, (int, float))
                              or not 0.0 <= value <= 1.0):
            raise CheckpointError(f"{path}: meta {key} must be in [0, 1], got {value!r:.40}")
        return value

    if kernel == "local":
        p = meta.get("p_involved", 0.2), meta.get("p_other", 0.02)
        return LearnedLocalProposal(net, weight(local_weight, "local_weight", DEFAULT_LOCAL_WEIGHT), *p,
                                    source=str(path), meta=meta)
    return LearnedMixture(LearnedProposal(net, source=str(path)),
                          float(weight(uniform_weight, "uniform_weight", DEFAULT_UNIFORM_WEIGHT)), meta)


register_proposal_loader(".pt", load_proposal)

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

:class:`LearnedProposal` wraps a trained net in the :class:`~nftorch.proposals.Proposal` protocol;
:func:`load_proposal` reads a checkpoint (``torch.load(weights_only=True)``) and returns it mixed
with the uniform proposal (:class:`~nftorch.proposals.DefensiveMixture`), which is what
``MPCConfig(proposal="checkpoints/proposal.pt")`` uses. Checkpoint layout (:func:`save_checkpoint`)::

    {"format": "nftorch-proposal", "version": 1, "config": {ProposalNetConfig fields},
     "state_dict": {name: tensor}, "meta": {free-form: str/int/float/list/dict only}}
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from .atomic import atomic_write_bytes
from .errors import CheckpointError, ConfigError
from .proposals import DefensiveMixture, PlanContext, register_proposal_loader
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
    path: str | os.PathLike, uniform_weight: float | None = None, horizon: int | None = None
) -> DefensiveMixture:
    """The checkpoint's :class:`LearnedProposal` mixed with the uniform proposal.

    ``uniform_weight`` ``w`` in ``[0, 1]``: ``g = (1 - w) g_net + w``; default the checkpoint's
    ``meta["uniform_weight"]``, else :data:`DEFAULT_UNIFORM_WEIGHT`.
    """
    net, meta = load_net(path, horizon)
    if uniform_weight is None:
        uniform_weight = meta.get("uniform_weight", DEFAULT_UNIFORM_WEIGHT)
        if isinstance(uniform_weight, bool) or not isinstance(uniform_weight, (int, float)) \
                or not 0.0 <= uniform_weight <= 1.0:
            raise CheckpointError(f"{path}: meta uniform_weight must be in [0, 1], got {uniform_weight!r:.40}")
    return DefensiveMixture(LearnedProposal(net, source=str(path)), float(uniform_weight))


register_proposal_loader(".pt", load_proposal)

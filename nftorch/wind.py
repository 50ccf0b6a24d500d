"""Wind: a uniform component plus a spatially correlated random component, seeded.

The wind changes the ground velocity in the vehicle model (2): ``q' = u [cos theta, sin theta] + w(q)``
(the aircraft flies its airspeed ``u`` and heading through moving air). The random component is a
stationary Gaussian field with squared-exponential correlation of length ``correlation_nm`` and
per-component standard deviation ``random_kt``, drawn by random Fourier features::

    w(q) = w0 + random_kt sqrt(2 / M) sum_m a_m cos(k_m . q + phi_m)
    k_m ~ N(0, I / l^2),  phi_m ~ U[0, 2 pi),  a_m ~ N(0, I_2)

A :class:`WindField` holds ``K`` independent realisations; candidate ``b`` of a rollout batch flies
realisation ``b % K`` (so ``samples * K`` candidates evaluate every plan under every realisation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import ConfigError
from .units import MIN_PER_HOUR


@dataclass(frozen=True)
class WindConfig:
    """Statistics of the wind (interface units).

    uniform_kt: ``(east, north)`` mean wind in kt; random_kt: standard deviation of each component
    of the correlated part; correlation_nm: its correlation length; n_modes: Fourier features.
    """

    uniform_kt: tuple[float, float] = (0.0, 0.0)
    random_kt: float = 0.0
    correlation_nm: float = 100.0
    n_modes: int = 16

    def __post_init__(self) -> None:
        if len(self.uniform_kt) != 2 or not all(math.isfinite(v) and abs(v) < 300 for v in self.uniform_kt):
            raise ConfigError(f"wind uniform_kt must be two finite numbers below 300 kt, got {self.uniform_kt!r}")
        if not (math.isfinite(self.random_kt) and 0 <= self.random_kt < 300):
            raise ConfigError(f"wind random_kt must be in [0, 300) kt, got {self.random_kt!r}")
        if not (math.isfinite(self.correlation_nm) and self.correlation_nm > 0):
            raise ConfigError(f"wind correlation_nm must be positive, got {self.correlation_nm!r}")
        if isinstance(self.n_modes, bool) or not isinstance(self.n_modes, int) or not 1 <= self.n_modes <= 4096:
            raise ConfigError(f"wind n_modes must be an integer in [1, 4096], got {self.n_modes!r}")

    @property
    def calm(self) -> bool:
        return self.uniform_kt == (0.0, 0.0) and self.random_kt == 0.0


class WindField:
    """``K`` realisations of a :class:`WindConfig` field, evaluated in internal units."""

    def __init__(self, config: WindConfig, length_scale_nm: float, realisations: int = 1, seed: int = 0,
                 dtype: torch.dtype = torch.float64, device=None):
        if isinstance(realisations, bool) or not isinstance(realisations, int) or realisations < 1:
            raise ConfigError(f"wind realisations must be a positive integer, got {realisations!r}")
        self.config, self.realisations, self.seed = config, realisations, seed
        gen = torch.Generator().manual_seed(seed)
        to_internal = 1.0 / (MIN_PER_HOUR * length_scale_nm)  # kt -> R/min
        m = config.n_modes
        ell = config.correlation_nm / length_scale_nm
        self.k = (torch.randn(realisations, m, 2, generator=gen, dtype=torch.float64) / ell).to(dtype=dtype, device=device)
        self.phi = (torch.rand(realisations, m, generator=gen, dtype=torch.float64) * 2 * math.pi).to(dtype=dtype, device=device)
        amp = torch.randn(realisations, m, 2, generator=gen, dtype=torch.float64) * math.sqrt(2.0 / m)
        self.amp = (amp * config.random_kt * to_internal).to(dtype=dtype, device=device)
        self.mean = torch.tensor(config.uniform_kt, dtype=dtype, device=device) * to_internal

    def velocity(self, q: torch.Tensor) -> torch.Tensor:
        """Wind ``(B, A, 2)`` at positions ``q`` ``(B, A, 2)``; candidate ``b`` sees realisation ``b % K``."""
        b = q.shape[0]
        idx = torch.arange(b, device=q.device) % self.realisations
        k, phi, amp = self.k[idx].to(q), self.phi[idx].to(q), self.amp[idx].to(q)  # (B, M, 2), (B, M)
        phase = torch.einsum("bad,bmd->bam", q, k) + phi.unsqueeze(1)  # (B, A, M)
        return self.mean.to(q) + torch.einsum("bam,bmd->bad", torch.cos(phase), amp)

    def components(self, batch: int, dtype: torch.dtype, device=None) -> tuple:
        """Per-candidate constants of the rollout's hot loop for a batch of ``batch`` candidates:
        ``(kx, ky, phi, ax, ay)`` each ``(B, M)`` and the mean ``(mx, my)`` (0-d), internal units."""
        idx = torch.arange(batch) % self.realisations
        k, phi, amp = self.k[idx], self.phi[idx], self.amp[idx]
        out = (k[..., 0], k[..., 1], phi, amp[..., 0], amp[..., 1], self.mean[0], self.mean[1])
        return tuple(t.to(dtype=dtype, device=device) for t in out)

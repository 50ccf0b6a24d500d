"""Degraded operation: ground-link faults and noisy surveillance in the MPC closed loop.

The paper's premise is self-separation with *optional* ground assistance: the navigation functions
on board keep aircraft apart whatever the ground does. Faults act between the ground MPC and the
aircraft (:class:`GroundLink`):

* ``link-loss``: no plan reaches the affected aircraft during ``[start, end)`` minutes;
* ``stale``: plans reach the affected aircraft ``delay`` sampling periods late;
* ``no-plan``: plans never reach the affected aircraft (the others get theirs);
* ``noise``: the MPC plans from surveyed states with Gaussian errors (``sigma`` nm, deg, kt) while
  the aircraft fly the true state.

Every uplinked plan is the ground's whole goal sequence (``N`` absolute goals). On board, an aircraft
flies goal ``age`` of the last plan it received (``age`` = sampling periods since that plan was
computed), and its final destination once the plan is used up or before any plan arrived. So during
a link loss it keeps flying the navigation-function law towards its last received goals, then its
final destination.

Spec strings (CLI ``--fault SPEC``, repeatable)::

    link-loss:START-END[:AC1,AC2]      e.g. link-loss:6-15 or link-loss:0-30:AC2
    stale:DELAY[:START-END][:AC1,...]   e.g. stale:1 or stale:2:0-30
    no-plan:AC1[,AC2]
    noise:POS_NM,HEADING_DEG,SPEED_KT  e.g. noise:2,3,10
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass

import torch

from .errors import ConfigError
from .units import nm_per_min_to_kt

KINDS = ("link-loss", "stale", "no-plan", "noise")


@dataclass(frozen=True)
class Fault:
    """One fault. ``aircraft`` empty means all aircraft; times in minutes (``end`` may be inf)."""

    kind: str
    start_min: float = 0.0
    end_min: float = math.inf
    aircraft: tuple[str, ...] = ()
    delay_steps: int = 0
    sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)  # nm, deg, kt

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"unknown fault kind {self.kind!r}; known: {', '.join(KINDS)}")
        if not (self.start_min >= 0 and self.end_min > self.start_min):
            raise ConfigError(f"fault {self.kind}: window must satisfy 0 <= start < end, got {self.start_min}-{self.end_min}")
        if self.kind == "stale" and not (isinstance(self.delay_steps, int) and self.delay_steps >= 1):
            raise ConfigError(f"fault stale: delay must be a positive integer of sampling periods, got {self.delay_steps!r}")
        if self.kind == "noise" and not all(math.isfinite(s) and s >= 0 for s in self.sigma):
            raise ConfigError(f"fault noise: sigmas must be finite and >= 0, got {self.sigma!r}")
        if self.kind == "no-plan" and not self.aircraft:
            raise ConfigError("fault no-plan needs the aircraft it affects, e.g. no-plan:AC1")

    def active_at(self, t_min: float) -> bool:
        return self.start_min <= t_min < self.end_min

    def affects(self, ac_id: str) -> bool:
        return not self.aircraft or ac_id in self.aircraft

    def to_dict(self) -> dict:
        d = asdict(self)
        d["end_min"] = None if math.isinf(self.end_min) else self.end_min
        return d


def _window(text: str, spec: str) -> tuple[float, float]:
    m = re.fullmatch(r"\s*([0-9.]+)\s*-\s*([0-9.]+|inf)\s*", text)
    if not m:
        raise ConfigError(f"fault {spec!r}: window must be START-END in minutes, got {text!r}")
    return float(m.group(1)), float(m.group(2))


def _numbers(text: str, spec: str, n: int) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"fault {spec!r}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n:
        raise ConfigError(f"fault {spec!r}: expected {n} comma-separated numbers, got {text!r}")
    return values


def parse_fault(spec: str) -> Fault:
    """Parse one ``--fault`` spec (module docstring); :class:`ConfigError` on malformed input."""
    if not isinstance(spec, str) or ":" not in spec:
        raise ConfigError(f"fault {spec!r}: expected KIND:ARGS with KIND one of {', '.join(KINDS)}")
    kind, *rest = spec.split(":")
    kind = kind.strip()
    if kind == "link-loss":
        if not 1 <= len(rest) <= 2:
            raise ConfigError(f"fault {spec!r}: expected link-loss:START-END[:AC1,AC2]")
        start, end = _window(rest[0], spec)
        ids = tuple(a.strip() for a in rest[1].split(",") if a.strip()) if len(rest) == 2 else ()
        return Fault(kind, start, end, ids)
    if kind == "stale":
        if not 1 <= len(rest) <= 3:
            raise ConfigError(f"fault {spec!r}: expected stale:DELAY[:START-END][:AC1,...]")
        try:
            delay = int(rest[0])
        except ValueError:
            raise ConfigError(f"fault {spec!r}: delay must be an integer number of sampling periods") from None
        start, end, ids = 0.0, math.inf, ()
        for part in rest[1:]:
            if re.fullmatch(r"\s*[0-9.]+\s*-\s*([0-9.]+|inf)\s*", part):
                start, end = _window(part, spec)
            else:
                ids = tuple(a.strip() for a in part.split(",") if a.strip())
        return Fault(kind, start, end, ids, delay_steps=delay)
    if kind == "no-plan":
        if len(rest) != 1:
            raise ConfigError(f"fault {spec!r}: expected no-plan:AC1[,AC2]")
        return Fault(kind, aircraft=tuple(a.strip() for a in rest[0].split(",") if a.strip()))
    if kind == "noise":
        if len(rest) != 1:
            raise ConfigError(f"fault {spec!r}: expected noise:POS_NM,HEADING_DEG,SPEED_KT")
        return Fault(kind, sigma=_numbers(rest[0], spec, 3))
    raise ConfigError(f"unknown fault kind {kind!r} in {spec!r}; known: {', '.join(KINDS)}")


def check_faults(faults: tuple[Fault, ...], ids: tuple[str, ...]) -> None:
    for f in faults:
        unknown = [a for a in f.aircraft if a not in ids]
        if unknown:
            raise ConfigError(f"fault {f.kind}: unknown aircraft {unknown}; the scenario has {list(ids)}")


class GroundLink:
    """What reaches each aircraft: the bookkeeping of uplinked plans under faults.

    ``on_board`` ``(A, N, 3)`` is the last goal sequence each aircraft received and ``age`` ``(A,)``
    how many sampling periods ago it was computed (``-1``: nothing received yet).
    """

    def __init__(self, faults: tuple[Fault, ...], ids: tuple[str, ...], horizon: int, dtype=torch.float64):
        check_faults(faults, ids)
        self.faults, self.ids, self.horizon = faults, ids, horizon
        self.sent: list[torch.Tensor] = []  # plans by MPC step
        self.on_board: torch.Tensor | None = None
        self.age = torch.full((len(ids),), -1, dtype=torch.long)
        self.windows: list[dict] = []  # per step, per aircraft: what happened (for result.json)

    def perceive(self, state: torch.Tensor, t_min: float, length_scale_nm: float, generator: torch.Generator):
        """The surveyed internal state ``(A, 4)`` the ground plans from (noise faults)."""
        noisy = state.clone()
        for (pos, hdg, spd), mask in self._noise(t_min):
            n = torch.randn(state.shape, generator=generator, dtype=torch.float64)
            scale = torch.tensor([pos / length_scale_nm, pos / length_scale_nm, math.radians(hdg),
                                  spd / nm_per_min_to_kt(length_scale_nm)], dtype=torch.float64)
            noisy = noisy + (n * scale * mask.unsqueeze(-1)).to(state)
        return noisy

    def _noise(self, t_min: float):
        """The noise faults active at ``t_min``: ``(sigma, mask)`` each, ``mask`` ``(A,)`` float64
        1 for the aircraft it affects."""
        for f in self.faults:
            if f.kind == "noise" and f.active_at(t_min):
                yield f.sigma, torch.tensor([f.affects(a) for a in self.ids], dtype=torch.float64)

    def survey_error_nm(self, t_min: float, ahead_min: float, speed_kt: float) -> torch.Tensor:
        """``(A,)`` one standard deviation (nm) of the error in each aircraft's predicted position
        ``ahead_min`` after a survey at ``t_min`` under the active noise faults (0 without any):
        the position error and what the heading and speed errors add by then at ``speed_kt``,
        ``sqrt(s_pos^2 + (v t s_hdg)^2 + (t s_spd)^2)`` (independent errors, summed over faults)."""
        var = torch.zeros(len(self.ids), dtype=torch.float64)
        hours = ahead_min / 60.0
        for (pos, hdg, spd), mask in self._noise(t_min):
            var = var + mask * (pos**2 + (speed_kt * hours * math.radians(hdg)) ** 2 + (hours * spd) ** 2)
        return var.sqrt()

    def _uplink(self, ac: str, t_min: float) -> tuple[int, bool]:
        """``(delay, blocked)`` of the uplink to aircraft ``ac`` at ``t_min``."""
        delay, blocked = 0, False
        for f in self.faults:
            if not f.affects(ac):
                continue
            if f.kind == "no-plan":
                blocked = True
            elif f.kind == "link-loss" and f.active_at(t_min):
                blocked = True
            elif f.kind == "stale" and f.active_at(t_min):
                delay = max(delay, f.delay_steps)
        return delay, blocked

    def unplanned(self, step: int, t_min: float, destinations: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """What the plan of MPC step ``step`` cannot change, for a ground that knows what its uplinks
        reach (an acknowledged datalink): ``(pinned, goals, unheld)``.

        ``pinned`` ``(A, N)``: the horizon segments each aircraft flies goals other than this plan's,
        ``goals`` ``(A, N, 3)`` those absolute goals (destinations elsewhere), ``unheld`` ``(A,)`` the
        aircraft without a fresh plan this step (they fly the law's speed). A blocked aircraft keeps
        what it has, goal ``age + 1`` onwards of its last plan, then its destination, over the whole
        horizon. A late one (``stale``, delay ``d``) flies during segment ``s < d`` goal ``d`` of the
        plan of step ``step + s - d`` (its destination before the first), and this plan from segment
        ``d`` on. None if this plan reaches every aircraft now. Call it before :meth:`deliver`."""
        n, horizon = len(self.ids), self.horizon
        pinned = torch.zeros(n, horizon, dtype=torch.bool)
        unheld = torch.zeros(n, dtype=torch.bool)
        goals = destinations.unsqueeze(1).expand(-1, horizon, -1).clone()
        for i, ac in enumerate(self.ids):
            delay, blocked = self._uplink(ac, t_min)
            if not blocked and delay == 0:
                continue
            unheld[i] = True
            if blocked:
                pinned[i] = True
                first = int(self.age[i]) + 1 if self.age[i] >= 0 else horizon
                for s in range(max(0, horizon - first)):
                    goals[i, s] = self.on_board[i, first + s].to(goals)
                continue
            for s in range(min(delay, horizon)):
                pinned[i, s] = True
                source = step + s - delay
                if source >= 0 and delay < horizon:
                    goals[i, s] = self.sent[source][i, delay].to(goals)
        return (pinned, goals, unheld) if bool(unheld.any()) else None

    def deliver(self, step: int, t_min: float, plan_goals: torch.Tensor, destinations: torch.Tensor) -> torch.Tensor:
        """Uplink the plan of MPC step ``step`` (``(A, N, 3)`` absolute goals); goals flown now ``(A, 3)``."""
        self.sent.append(plan_goals)
        if self.on_board is None:
            self.on_board = plan_goals.new_zeros(plan_goals.shape)
        events = []
        for i, ac in enumerate(self.ids):
            delay, blocked = self._uplink(ac, t_min)
            source = step - delay
            if blocked or source < 0:
                if self.age[i] >= 0:
                    self.age[i] += 1
                events.append("blocked" if blocked else "waiting")
                continue
            self.on_board[i] = self.sent[source][i]
            self.age[i] = delay
            events.append("delayed" if delay else "delivered")
        self.windows.append({"step": step, "t_min": t_min, "uplink": dict(zip(self.ids, events))})
        use_plan = (self.age >= 0) & (self.age < self.horizon)
        idx = self.age.clamp(0, self.horizon - 1)
        flown = self.on_board[torch.arange(len(self.ids)), idx]
        return torch.where(use_plan.unsqueeze(-1), flown, destinations)

    def record(self) -> dict:
        """The fault specs and the per-step uplink events, for ``result.json``."""
        return {"faults": [f.to_dict() for f in self.faults], "uplink": self.windows}

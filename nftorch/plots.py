"""Figures of runs and of the navigation field (matplotlib, interface units).

Figures are built with the object-oriented API (:class:`matplotlib.figure.Figure`, no pyplot), so
plotting never selects, changes or needs a GUI backend, works headless and keeps no figure alive
after the function returns. Every function writes its file atomically and returns its path; the
format follows the suffix (PNG by default).

All run plots show candidate 0 of a :class:`~nftorch.rollout.Trajectory`, and each aircraft only
while it flies: up to and including its arrival sample (after which it has left the sector).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from .errors import ConfigError
from .atomic import PathLike, savefig_atomic
from .physics.field import FieldParams, navigation_field


# ------------------------------------------------------------------------------------ helpers
class RunData(NamedTuple):
    """Candidate 0 of a trajectory as numpy arrays (interface units).

    pos ``(A, K+1, 2)`` nm; speed ``(A, K+1)`` kt; times ``(K+1,)`` min; flying ``(A, K+1)`` bool
    (active, or the arrival sample); last ``(A,)`` index of each aircraft's last plotted sample;
    arrived ``(A,)`` bool.
    """

    pos: np.ndarray
    speed: np.ndarray
    times: np.ndarray
    flying: np.ndarray
    last: np.ndarray
    arrived: np.ndarray



def _workspace_axes(ax: Any, radius_nm: float) -> None:
    """Square, equal-aspect axes in nm framing the workspace disc."""
    lim = 1.05 * radius_nm
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.grid(True, lw=0.3, alpha=0.5)

def run_data(traj: Any, start_time_min: float = 0.0) -> RunData:
    """Extract candidate 0 of ``traj`` as :class:`RunData`."""
    with torch.no_grad():
        pos = traj.positions_nm[0].detach().to("cpu", torch.float64).numpy()
        speed = traj.speeds_kt[0].detach().to("cpu", torch.float64).numpy()
        active = traj.active[0].detach().cpu().numpy()
        arrival = traj.arrival_step()[0].cpu().numpy()
    flying = active.copy()
    flying[:, 1:] |= active[:, :-1]
    n_samples = pos.shape[1]
    times = start_time_min + np.arange(n_samples) * traj.dt
    return RunData(pos, speed, times, flying, np.minimum(arrival, n_samples - 1), arrival < n_samples)


def nearest_distance_nm(data: RunData) -> tuple[np.ndarray, np.ndarray]:
    """Per aircraft and sample, the distance to the nearest other flying aircraft and its index.

    Returns ``(dist (A, K+1), partner (A, K+1))``; ``dist`` is NaN (partner -1) where the aircraft
    is not flying or no other aircraft is.
    """
    n = data.pos.shape[0]
    dist = np.full(data.flying.shape, np.nan)
    partner = np.full(data.flying.shape, -1)
    for i in range(n):
        d = np.hypot(*(data.pos[:, :, :] - data.pos[i][None]).transpose(2, 0, 1))  # (A, K+1)
        d[~data.flying] = np.inf
        d[i] = np.inf
        j = d.argmin(0)
        dmin = d[j, np.arange(d.shape[1])]
        ok = np.isfinite(dmin) & data.flying[i]
        dist[i, ok] = dmin[ok]
        partner[i, ok] = j[ok]
    return dist, partner


def literal(text: str) -> str:
    """``text`` shown as is by matplotlib: ``$`` does not start mathtext, and a leading ``_``
    does not hide a legend entry."""
    text = str(text).replace("$", r"\$")
    return "\u200b" + text if text.startswith("_") else text


def _colors(n: int) -> list:
    import matplotlib

    if n <= 10:
        return [matplotlib.colormaps["tab10"](i) for i in range(n)]
    if n <= 20:
        return [matplotlib.colormaps["tab20"](i) for i in range(n)]
    return list(matplotlib.colormaps["turbo"](np.linspace(0.05, 0.95, n)))


def _figure(nrows: int = 1, ncols: int = 1, figsize: tuple[float, float] = (7.0, 6.0)):
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _line_styles(curves: Sequence[np.ndarray]) -> list:
    """Solid, except a curve equal to an earlier one (symmetric encounters), which is dashed so
    that the colours of both show."""
    styles: list = []
    for i, c in enumerate(curves):
        dup = sum(1 for j in range(i) if c.shape == curves[j].shape
                  and np.allclose(c, curves[j], rtol=1e-6, atol=1e-6, equal_nan=True))
        styles.append("-" if dup == 0 else (4 * (dup - 1), (4, 4 * dup)))
    return styles


def _plain_log_axis(axis) -> None:
    """Log axis labelled with plain numbers (1, 2, 5, 10, 20, ...) instead of powers of ten."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def _legend_cols(n: int) -> int:
    return 1 if n <= 8 else math.ceil(n / 8)


def _as_goals(goals_nm: Any, n_aircraft: int) -> np.ndarray | None:
    if goals_nm is None:
        return None
    g = goals_nm.detach().cpu().numpy() if isinstance(goals_nm, torch.Tensor) else np.asarray(goals_nm)
    g = g.astype(np.float64)
    if g.ndim != 3 or g.shape[0] != n_aircraft or g.shape[2] != 2:
        raise ConfigError(f"goals_nm must be (A={n_aircraft}, n, 2), got {tuple(g.shape)}")
    return g


def _draw_trajectories(ax, data: RunData, scenario: Any, goals: np.ndarray | None,
                       show_closest: bool, colors: list, legend: bool) -> None:
    """Workspace, paths, start/destination markers, goals and closest approach on ``ax``."""
    R = scenario.workspace_radius_nm
    ax.add_patch(Circle((0, 0), R, fill=False, color="0.4", lw=1.0, ls="-"))
    styles = _line_styles([data.pos[i, : data.last[i] + 1] for i in range(data.pos.shape[0])])
    for i, ac in enumerate(scenario.aircraft):
        c = colors[i]
        p = data.pos[i, : data.last[i] + 1]
        ax.plot(p[:, 0], p[:, 1], color=c, lw=1.6, ls=styles[i], label=literal(ac.id), zorder=3)
        ax.plot(ac.x_nm, ac.y_nm, "o", color=c, ms=6, mec="k", mew=0.6, zorder=4)
        ax.plot(ac.dest_x_nm, ac.dest_y_nm, "x", color=c, ms=8, mew=2.0, zorder=4)
        if not data.arrived[i]:
            ax.plot(p[-1, 0], p[-1, 1], "s", color=c, ms=5, mec="k", mew=0.6, zorder=4)
        if goals is not None:
            ax.plot(goals[i, :, 0], goals[i, :, 1], ".", color=c, ms=3, alpha=0.6, zorder=2)
    if show_closest and data.pos.shape[0] > 1:
        dist, partner = nearest_distance_nm(data)
        if np.isfinite(dist).any():
            i, k = np.unravel_index(np.nanargmin(dist), dist.shape)
            j = partner[i, k]
            for a in (i, j):
                r = scenario.aircraft[a].radius_nm
                ax.add_patch(Circle(tuple(data.pos[a, k]), r, fill=True, alpha=0.25, color=colors[a], zorder=5))
                ax.add_patch(Circle(tuple(data.pos[a, k]), r, fill=False, lw=1.0, color=colors[a], zorder=5))
            seg = data.pos[[i, j], k]
            ax.plot(seg[:, 0], seg[:, 1], ":", color="k", lw=1.0, zorder=5)
            ax.plot(seg[:, 0], seg[:, 1], "o", mfc="none", mec="k", ms=7, mew=1.0, zorder=5)
            pair = f"{literal(scenario.aircraft[i].id)}-{literal(scenario.aircraft[j].id)}"
            ax.annotate(f"closest approach {dist[i, k]:.1f} nm\n{pair} at t = {data.times[k]:.1f} min",
                        xy=seg.mean(0), xytext=(8, 8), textcoords="offset points", fontsize=7, color="0.15",
                        bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", alpha=0.85), zorder=6)
    _workspace_axes(ax, R)
    if legend:
        handles, labels = ax.get_legend_handles_labels()
        handles += [Line2D([], [], ls="", marker="o", color="0.6", mec="k", mew=0.6, label="start"),
                    Line2D([], [], ls="", marker="x", color="0.3", mew=2.0, label="destination")]
        if not data.arrived.all():
            handles.append(Line2D([], [], ls="", marker="s", color="0.6", mec="k", mew=0.6, ms=5,
                                  label="last position\n(not arrived)"))
        if goals is not None:
            handles.append(Line2D([], [], ls="", marker=".", color="0.3", label="applied goals"))
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8,
                  ncols=_legend_cols(len(handles)), frameon=False)


# --------------------------------------------------------------------------------- run plots
def plot_trajectories(traj: Any, scenario: Any, path: PathLike, goals_nm: Any = None,
                      title: str | None = None, show_closest: bool = True) -> Path:
    """Flown paths in the workspace disc: one colour per aircraft, start (o), destination (x),
    applied intermediate goals ``goals_nm`` ``(A, n, 2)`` as dots, and the protected zones at the
    closest approach (``show_closest``). Returns ``path``."""
    data = run_data(traj)
    goals = _as_goals(goals_nm, data.pos.shape[0])
    fig, axes = _figure(figsize=(7.5, 6.0))
    ax = axes[0, 0]
    _draw_trajectories(ax, data, scenario, goals, show_closest, _colors(data.pos.shape[0]), legend=True)
    ax.set_title(literal(title or f"{scenario.name}: trajectories"))
    return savefig_atomic(fig, path)


def plot_speeds(traj: Any, scenario: Any, path: PathLike, title: str | None = None,
                start_time_min: float = 0.0) -> Path:
    """Speed (kt) against time (min) per aircraft until arrival, with the speed envelope dashed
    and shaded. Returns ``path``."""
    data = run_data(traj, start_time_min)
    lo, hi = scenario.speed_limits_kt
    fig, axes = _figure(figsize=(8.0, 4.5))
    ax = axes[0, 0]
    ax.axhspan(lo, hi, color="tab:green", alpha=0.08, lw=0, label="speed envelope")
    for v in (lo, hi):
        ax.axhline(v, color="tab:green", ls="--", lw=1.0)
    colors = _colors(data.pos.shape[0])
    styles = _line_styles([data.speed[i, : data.last[i] + 1] for i in range(data.pos.shape[0])])
    for i, ac in enumerate(scenario.aircraft):
        n = data.last[i] + 1
        ax.plot(data.times[:n], data.speed[i, :n], color=colors[i], lw=1.6, ls=styles[i], label=literal(ac.id))
    flown = data.speed[data.flying]
    top = max(hi, float(np.nanmax(flown)) if flown.size else hi)
    bottom = min(lo, float(np.nanmin(flown)) if flown.size else lo)
    pad = 0.06 * (top - bottom)
    ax.set_ylim(bottom - pad, top + pad)
    ax.set_xlim(data.times[0], data.times[-1])
    ax.set_xlabel("time (min)")
    ax.set_ylabel("speed (kt)")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False,
              ncols=_legend_cols(scenario.n_aircraft + 1))
    ax.set_title(literal(title or f"{scenario.name}: speeds ({lo:g}-{hi:g} kt envelope)"))
    return savefig_atomic(fig, path)


def plot_separation(traj: Any, scenario: Any, path: PathLike, title: str | None = None,
                    start_time_min: float = 0.0, log_y: bool = True) -> Path:
    """Distance (nm) from each aircraft to the nearest other flying aircraft against time (min),
    with the loss-of-separation threshold ``r_i + r_j`` (red, dashed) and the overall minimum
    marked. Log y axis by default. Returns ``path``."""
    data = run_data(traj, start_time_min)
    n = data.pos.shape[0]
    fig, axes = _figure(figsize=(8.0, 4.5))
    ax = axes[0, 0]
    radii = np.array([ac.radius_nm for ac in scenario.aircraft])
    pair_sums = radii[:, None] + radii[None, :]
    thresholds = sorted({float(pair_sums.min()), float(pair_sums.max())}) if n > 1 else []
    for t in thresholds:
        ax.axhline(t, color="tab:red", ls="--", lw=1.2)
    if thresholds:
        ax.plot([], [], color="tab:red", ls="--", lw=1.2,
                label="loss of separation\n(r_i + r_j = " + " - ".join(f"{t:g}" for t in thresholds) + " nm)")
    dist, _ = nearest_distance_nm(data) if n > 1 else (np.full(data.flying.shape, np.nan), None)
    colors, styles = _colors(n), _line_styles(list(dist))
    for i, ac in enumerate(scenario.aircraft):
        ax.plot(data.times, dist[i], color=colors[i], lw=1.6, ls=styles[i], label=literal(ac.id))
    finite = np.isfinite(dist)
    if finite.any():
        i, k = np.unravel_index(np.nanargmin(dist), dist.shape)
        d = dist[i, k]
        ax.plot(data.times[k], d, "v", color="k", ms=6, zorder=5, clip_on=False, label=f"minimum {d:.2f} nm")
        top = float(np.nanmax(dist))
        lowest = min(d, thresholds[0]) if thresholds else d
        if log_y and lowest > 0:
            ax.set_yscale("log")
            ax.set_ylim(lowest / 1.6, top * 1.6)
            _plain_log_axis(ax.yaxis)
        else:
            ax.set_ylim(0.0, 1.08 * max(top, thresholds[-1] if thresholds else top))
    else:
        ax.text(0.5, 0.5, "fewer than two aircraft flying at any time", transform=ax.transAxes,
                ha="center", va="center", color="0.4")
        ax.set_ylim(0.0, 2.0 * scenario.workspace_radius_nm)
    ax.set_xlim(data.times[0], data.times[-1])
    ax.set_xlabel("time (min)")
    ax.set_ylabel("distance to nearest aircraft (nm)")
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False,
              ncols=_legend_cols(n + 2))
    ax.set_title(literal(title or f"{scenario.name}: separation"))
    return savefig_atomic(fig, path)


def plot_comparison_trajectories(runs: Sequence[tuple[str, Any]], scenario: Any, path: PathLike,
                                 ncols: int | None = None, title: str | None = None,
                                 goals_nm: Sequence[Any] | None = None) -> Path:
    """Small multiples: one trajectory panel per ``(label, traj)`` run of the same ``scenario``,
    titled with the label and the run's minimum separation; ``goals_nm`` optionally one
    ``(A, n, 2)`` array (or None) per run. Returns ``path``."""
    runs = list(runs)
    if not runs:
        raise ConfigError("plot_comparison_trajectories: no runs given")
    if goals_nm is not None and len(goals_nm) != len(runs):
        raise ConfigError(f"plot_comparison_trajectories: {len(goals_nm)} goal arrays for {len(runs)} runs")
    ncols = ncols or min(len(runs), 3)
    nrows = math.ceil(len(runs) / ncols)
    fig, axes = _figure(nrows, ncols, figsize=(3.6 * ncols + 1.2, 3.6 * nrows + 0.4))
    colors = _colors(scenario.n_aircraft)
    all_arrived = True
    for idx, ax in enumerate(axes.flat):
        if idx >= len(runs):
            ax.set_axis_off()
            continue
        label, traj = runs[idx]
        data = run_data(traj)
        all_arrived &= bool(data.arrived.all())
        goals = _as_goals(goals_nm[idx], data.pos.shape[0]) if goals_nm is not None else None
        _draw_trajectories(ax, data, scenario, goals, True, colors, legend=False)
        dist, _ = nearest_distance_nm(data) if data.pos.shape[0] > 1 else (np.array([np.nan]), None)
        sep = f"min sep {np.nanmin(dist):.1f} nm" if np.isfinite(dist).any() else "min sep n/a"
        ax.set_title(f"{literal(label)}\n{sep}", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_size(8)
        ax.yaxis.label.set_size(8)
        for t in ax.texts:
            t.set_fontsize(6)
    handles = [Line2D([], [], color=colors[i], lw=1.6, label=literal(ac.id)) for i, ac in enumerate(scenario.aircraft)]
    handles += [Line2D([], [], ls="", marker="o", color="0.6", mec="k", mew=0.6, label="start"),
                Line2D([], [], ls="", marker="x", color="0.3", mew=2.0, label="destination")]
    if not all_arrived:
        handles.append(Line2D([], [], ls="", marker="s", color="0.6", mec="k", mew=0.6, ms=5,
                              label="last position\n(not arrived)"))
    fig.legend(handles=handles, loc="outside right upper", fontsize=8, frameon=False)
    fig.suptitle(literal(title or f"{scenario.name}: trajectories"))
    return savefig_atomic(fig, path)


# ------------------------------------------------------------------------------- field plot
def field_grid(n: int = 201, k: float | None = None, eps_nh: float | None = None,
               goal_heading_deg: float = 90.0, radius: float = 1e-3
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One aircraft's navigation function on an ``n x n`` grid over ``[-1, 1]^2`` (normalised
    units: workspace radius 1, goal at the origin, desired heading ``goal_heading_deg``, protected
    radius ``radius``, no other aircraft), :class:`FieldParams` defaults unless ``k``/``eps_nh``.

    Returns ``(x (n,), y (n,), phi (n, n), grad_x (n, n), grad_y (n, n))`` indexed ``[iy, ix]``,
    NaN outside the workspace.
    """
    if isinstance(n, bool) or not isinstance(n, int) or not 11 <= n <= 2001:
        raise ConfigError(f"field grid size must be an integer in [11, 2001], got {n!r}")
    if not (isinstance(goal_heading_deg, (int, float)) and math.isfinite(goal_heading_deg)):
        raise ConfigError(f"goal heading must be a finite number of degrees, got {goal_heading_deg!r}")
    changes = {name: v for name, v in (("k", k), ("eps_nh", eps_nh)) if v is not None}
    for name, v in changes.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"field {name} must be a positive finite number, got {v!r}")
    params = dataclasses.replace(FieldParams(), **changes)
    x = np.linspace(-1.0, 1.0, n)
    xx, yy = np.meshgrid(x, x)
    inside = np.hypot(xx, yy) < 1.0 - radius - 1e-9
    q = torch.tensor(np.stack((xx[inside], yy[inside]), -1), dtype=torch.float64)[:, None, :]  # (B, 1, 2)
    goal = torch.zeros_like(q)
    heading = torch.full(q.shape[:2], math.radians(goal_heading_deg), dtype=torch.float64)
    radii = torch.tensor([radius], dtype=torch.float64)
    with torch.no_grad():
        ev = navigation_field(q, goal, heading, radii, params)
    phi, gx, gy = (np.full(xx.shape, np.nan) for _ in range(3))
    phi[inside] = ev.phi[:, 0].numpy()
    gx[inside] = ev.grad[:, 0, 0].numpy()
    gy[inside] = ev.grad[:, 0, 1].numpy()
    return x, x, phi, gx, gy


def plot_field(path: PathLike, k: float | None = None, eps_nh: float | None = None,
               goal_heading_deg: float = 90.0, n: int = 201, title: str | None = None) -> Path:
    """Paper Fig. 1: a single aircraft's dipolar navigation function without obstacles.

    Filled contours of ``Phi`` over the workspace disc (normalised: radius 1, goal at the origin)
    and streamlines of ``-grad Phi``, which reach the goal along the desired heading
    ``goal_heading_deg`` (default +90 deg: parallel to the y axis). Returns ``path``.
    """
    x, y, phi, gx, gy = field_grid(n, k, eps_nh, goal_heading_deg)
    params = dataclasses.replace(FieldParams(), **{a: v for a, v in (("k", k), ("eps_nh", eps_nh)) if v is not None})
    fig, axes = _figure(figsize=(7.0, 6.0))
    ax = axes[0, 0]
    levels = np.linspace(0.0, 1.0, 21)
    cf = ax.contourf(x, y, np.ma.masked_invalid(phi), levels=levels, cmap="viridis")
    ax.contour(x, y, np.ma.masked_invalid(phi), levels=levels[::2], colors="k", linewidths=0.3, alpha=0.5)
    fig.colorbar(cf, ax=ax, label=r"$\Phi$", ticks=levels[::4])
    u, v = np.ma.masked_invalid(-gx), np.ma.masked_invalid(-gy)
    ax.streamplot(x, y, u, v, density=1.3, color="w", linewidth=0.7, arrowsize=0.8)
    ax.add_patch(Circle((0, 0), 1.0, fill=False, color="k", lw=1.2))
    h = math.radians(goal_heading_deg)
    ax.annotate("", xy=(0.22 * math.cos(h), 0.22 * math.sin(h)), xytext=(0, 0),
                arrowprops=dict(arrowstyle="-|>", color="tab:red", lw=2.0))
    ax.plot(0, 0, "o", color="tab:red", ms=6, mec="k", zorder=5,
            label=rf"goal, desired heading $\theta_d$ = {goal_heading_deg:g}$\degree$")
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-1.05, 1.05)
    ax.set_aspect("equal")
    ax.set_xlabel("x / R (workspace radius)")
    ax.set_ylabel("y / R")
    ax.legend(loc="lower left", fontsize=8, framealpha=0.9)
    ax.set_title(literal(title) if title else f"Dipolar navigation function, no obstacles (k = {params.k:g}, "
                          rf"$\epsilon_{{nh}}$ = {params.eps_nh:g})" + "\nstreamlines of $-\\nabla\\Phi$")
    return savefig_atomic(fig, path)


# ------------------------------------------------------------------------------- animation
#: the most frames :func:`animate_run` renders (a larger --every-min keeps a long run below it)
MAX_ANIMATION_FRAMES = 3000


def animation_times(tracks: Any, every_min: float = 1.0) -> np.ndarray:
    """Frame times (min) of an animation of ``tracks`` (``{id: (n, 5)}`` rows of a trajectory CSV,
    see :func:`nftorch.io.read_trajectory_csv`): ``t0, t0 + every_min, ...`` and the last time."""
    if not (isinstance(every_min, (int, float)) and math.isfinite(every_min) and every_min > 0):
        raise ConfigError(f"animation: every_min must be a positive number of minutes, got {every_min!r}")
    rows = [np.asarray(r, dtype=np.float64) for r in dict(tracks).values()]
    rows = [r for r in rows if r.ndim == 2 and r.shape[0] > 0]
    if not rows:
        raise ConfigError("animation: the trajectory has no rows")
    t0 = min(float(r[0, 0]) for r in rows)
    t1 = max(float(r[-1, 0]) for r in rows)
    n = int(math.floor((t1 - t0) / every_min + 1e-9)) + 1
    if n > MAX_ANIMATION_FRAMES:
        raise ConfigError(f"animation: {n} frames at one every {every_min:g} min over {t1 - t0:g} min; "
                          f"at most {MAX_ANIMATION_FRAMES} (use a larger every_min)")
    times = t0 + every_min * np.arange(n)
    if t1 - times[-1] > 1e-6:
        times = np.append(times, t1)
    return times


def animate_run(tracks: Any, scenario: Any, path: PathLike, *, fps: float = 10.0, every_min: float = 1.0,
                arrival_time_min: Any = None, title: str | None = None, dpi: int = 80) -> Path:
    """An animated GIF of a run: each aircraft's trail, its position (a triangle pointing along its
    heading) with the protected zone of radius ``r_i`` to scale (red while the aircraft has lost
    separation), start (o) and destination (x) markers, the workspace circle, and the time and
    current minimum separation in the title. One frame every ``every_min`` simulated minutes plus
    the last instant, ``fps`` frames per second.

    ``tracks`` is ``{id: (n, 5) [t_min, x_nm, y_nm, heading_deg, speed_kt]}`` (the rows of
    ``trajectory.csv``, :func:`nftorch.io.read_trajectory_csv`) with exactly ``scenario``'s ids.
    An aircraft is drawn until its last row; it has arrived there when ``arrival_time_min[id]`` is
    a number or its rows end before the last time of the run. Written atomically; returns ``path``.
    """
    import os
    import tempfile

    import matplotlib.colors
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from .atomic import atomic_write_bytes

    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ConfigError(f"{path}: the animation must be a .gif file")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= 100):
        raise ConfigError(f"animation: fps must be in (0, 100], got {fps!r}")
    tracks = dict(tracks)
    ids = list(scenario.ids)
    if set(tracks) != set(ids):
        extra, missing = sorted(set(tracks) - set(ids)), sorted(set(ids) - set(tracks))
        raise ConfigError(f"animation: trajectory aircraft do not match scenario {scenario.name!r}"
                          + (f"; not in the scenario: {', '.join(extra)}" if extra else "")
                          + (f"; no rows for: {', '.join(missing)}" if missing else ""))
    rows = [np.asarray(tracks[i], dtype=np.float64) for i in ids]
    for i, r in zip(ids, rows):
        if r.ndim != 2 or r.shape[0] == 0 or r.shape[1] != 5:
            raise ConfigError(f"animation: aircraft {i!r} has no usable trajectory rows")
        if not np.isfinite(r).all():
            raise ConfigError(f"animation: aircraft {i!r} has non-finite trajectory values")
        if np.any(np.diff(r[:, 0]) <= 0):
            raise ConfigError(f"animation: aircraft {i!r}: trajectory times are not increasing")
    times = animation_times(dict(zip(ids, rows)), every_min)
    t_end = times[-1]
    arrival = dict(arrival_time_min or {})
    arrived = np.array([arrival.get(i) is not None or r[-1, 0] < t_end - 1e-6 for i, r in zip(ids, rows)])
    radii = np.array([ac.radius_nm for ac in scenario.aircraft])
    n = len(ids)
    colors = _colors(n)
    R = scenario.workspace_radius_nm

    fig = Figure(figsize=(7.5, 6.0), dpi=dpi)
    ax = fig.add_axes((0.09, 0.08, 0.66, 0.82))
    ax.add_patch(Circle((0, 0), R, fill=False, color="0.4", lw=1.0))
    trails, markers, zones = [], [], []
    for a, ac in enumerate(scenario.aircraft):
        c = colors[a]
        ax.plot(ac.x_nm, ac.y_nm, "o", color=c, ms=5, mec="k", mew=0.5, alpha=0.6, zorder=3)
        ax.plot(ac.dest_x_nm, ac.dest_y_nm, "x", color=c, ms=8, mew=2.0, zorder=3)
        trails.append(ax.plot([], [], color=c, lw=1.4, label=literal(ac.id), zorder=2)[0])
        markers.append(ax.plot([], [], ls="", color=c, ms=7, mec="k", mew=0.6, zorder=5)[0])
        zone = Circle((0, 0), radii[a], fc=(*c[:3], 0.35), ec=c, lw=1.0, zorder=6, visible=False)
        ax.add_patch(zone)
        zones.append(zone)
    _workspace_axes(ax, R)
    handles, _ = ax.get_legend_handles_labels()
    handles += [Line2D([], [], ls="", marker="o", color="0.6", mec="k", mew=0.5, label="start"),
                Line2D([], [], ls="", marker="x", color="0.3", mew=2.0, label="destination"),
                Line2D([], [], ls="", marker="o", color="0.5", alpha=0.35, ms=9,
                       label="protected zone r_i\n(to scale; red: lost\nseparation)")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8,
              ncols=_legend_cols(len(handles)), frameon=False)
    heading_title = literal(title or f"{scenario.name}")

    def draw(t: float) -> None:
        pos = np.full((n, 2), np.nan)
        for a, r in enumerate(rows):
            k = int(np.searchsorted(r[:, 0], t + 1e-9, side="right"))
            flying = r[0, 0] <= t + 1e-9 and (t <= r[-1, 0] + 1e-9) and not (arrived[a] and t > r[-1, 0] + 1e-9)
            if k == 0:
                trails[a].set_data([], [])
            else:
                x, y = r[:k, 1], r[:k, 2]
                if k < len(r) and t > r[k - 1, 0] + 1e-9:  # between two rows: interpolate
                    w = (t - r[k - 1, 0]) / (r[k, 0] - r[k - 1, 0])
                    xy = (1 - w) * r[k - 1, 1:3] + w * r[k, 1:3]
                    x, y = np.append(x, xy[0]), np.append(y, xy[1])
                trails[a].set_data(x, y)
                trails[a].set_alpha(1.0 if flying else 0.45)
            if flying and k > 0:
                pos[a] = (trails[a].get_xdata()[-1], trails[a].get_ydata()[-1])
                markers[a].set_data([pos[a, 0]], [pos[a, 1]])
                markers[a].set_marker((3, 0, r[k - 1, 3] - 90.0))
                markers[a].set_visible(True)
                zones[a].set_center(tuple(pos[a]))
                zones[a].set_visible(True)
            else:
                markers[a].set_visible(False)
                zones[a].set_visible(False)
        live = np.flatnonzero(np.isfinite(pos[:, 0]))
        sep_text = ""
        lost = np.zeros(n, dtype=bool)
        if len(live) > 1:
            p = pos[live]
            d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
            np.fill_diagonal(d, np.inf)
            close = d < radii[live][:, None] + radii[live][None, :]
            lost[live] = close.any(1)
            sep_text = f", min separation {d.min():.1f} nm"
        for a in range(n):
            c = matplotlib.colors.to_rgba("tab:red") if lost[a] else colors[a]
            zones[a].set_facecolor((*c[:3], 0.35))
            zones[a].set_edgecolor(c)
        title_artist.set_text(f"{heading_title}: t = {t:.1f} min\n{len(live)}/{n} flying{sep_text}")

    # blitting: the static background (axes, ticks, legend, markers) is rendered once; each frame
    # restores it and draws only the moving artists (several times faster than full redraws)
    canvas = FigureCanvasAgg(fig)
    title_artist = ax.set_title(" \n ", fontsize=10)
    dynamic = [*trails, *markers, *zones, title_artist]
    for art in dynamic:
        art.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    writer = _blit_pillow_writer()(fps=fps)
    with tempfile.TemporaryDirectory(prefix="nftorch-gif-") as tmp:
        tmp_path = os.path.join(tmp, "animation.gif")
        writer.setup(fig, tmp_path, dpi=fig.dpi)
        for t in times:
            draw(float(t))
            canvas.restore_region(background)
            for art in dynamic:
                fig.draw_artist(art)
            writer.grab_canvas(canvas)
        writer.finish()
        with open(tmp_path, "rb") as f:
            data = f.read()
    return atomic_write_bytes(path, data)


def _blit_pillow_writer():
    from matplotlib.animation import PillowWriter
    from PIL import Image

    class BlitPillowWriter(PillowWriter):
        """PillowWriter taking frames from an already drawn Agg canvas (no full redraw), quantised
        to a 255-colour palette with the fast octree method."""

        def grab_canvas(self, canvas) -> None:
            w, h = canvas.get_width_height(physical=True)
            im = Image.frombuffer("RGBA", (w, h), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
            self._frames.append(im.convert("RGB").quantize(255, method=Image.Quantize.FASTOCTREE))

    return BlitPillowWriter

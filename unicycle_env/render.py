"""Frames drawn like the paper's figures (Figures 3, 6, 11, 13, 15).

Vehicles are filled discs of their body diameter with an inner triangle whose vertex is the
front point z_i; around z_i the detection (dashed), conflict (fine) and avoidance (bold)
circles; the front point and the centroid leave fine trails; references are bold light lines;
obstacles light red discs with a cross; movers orange discs; sensed estimates small crosses.
A world of more than :data:`SWARM_VIEW` vehicles is drawn as a swarm instead (the circles and
crosses of each vehicle would cover the scene): bodies, obstacles and movers to scale,
set-points as small grey crosses, front-point trails as thin lines, the vehicles at their
set-points (``at_goal``, given by the caller) green and the others blue. matplotlib is imported
only when a frame is drawn.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from .world import MOVING, World

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["Renderer", "draw_world", "SWARM_VIEW"]

SWARM_VIEW = 32
"""Most vehicles :func:`draw_world` draws one by one with their circles; more: the swarm view."""

COLORS = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown",
          "tab:pink", "tab:olive", "tab:cyan", "tab:gray"]


def _design_radii(world: World, i: int) -> tuple[float, float, float]:
    d = world.designs[i].get("moving") or world.designs[i].get("static")
    assert d is not None  # (every vehicle has a moving or a static design)
    return d.R, d.r_bar, d.r


def draw_world(ax: Axes, world: World, b: int = 0,
               trails: Sequence[np.ndarray | Sequence[tuple[float, float, float, float]]]
               | None = None,
               show_estimates: bool = True, at_goal: np.ndarray | None = None) -> None:
    """Draw world ``b`` of ``world`` on a matplotlib axes (see the module docstring);
    ``at_goal`` ``(N,)``: the vehicles the swarm view draws as arrived."""
    from matplotlib.patches import Circle as Disc
    from matplotlib.patches import Polygon

    W = world.bounds["arena"]
    ax.set_xlim(-W, W)
    ax.set_ylim(-W, W)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.2)
    if world.N > SWARM_VIEW:
        _draw_swarm(ax, world, b, trails, at_goal)
        return
    from .trajectories import lissajous

    ref_params = {k: v[b] for k, v in world.ref.items()}
    freq = ref_params["freq"][ref_params["freq"] > 0]
    period = min(2 * np.pi / freq.min(), 2000.0) if freq.size else 0.0
    ts = world.t[b] + np.linspace(0.0, period, 2001)
    z_ref = lissajous(ts[:, None], **ref_params)[0]  # (T, N, 2)
    for i in range(world.N):
        c = COLORS[i % len(COLORS)]
        ax.plot(z_ref[:, i, 0], z_ref[:, i, 1], color=c, alpha=0.25, lw=4, zorder=1)
        if not np.any(ref_params["amp"][i]):
            ax.plot(*ref_params["center"][i], marker="o", mfc="none", color=c, ms=10)
            ax.plot(*ref_params["center"][i], marker="x", color=c, ms=8)
    for m in range(world.M):
        cx, cy = world.obstacles[b, m]
        d = world.diam[world.N + m]
        ax.add_patch(Disc((cx, cy), d / 2, color="lightcoral", alpha=0.6, zorder=2))
        ax.plot(cx, cy, marker="+", color="darkred", ms=10, zorder=3)
    pos = world.entity_positions()[b]
    for j in range(world.P):
        e = world.N + world.M + j
        ax.add_patch(Disc(tuple(pos[e]), world.diam[e] / 2, color="orange", alpha=0.6, zorder=2))
        ax.plot(*pos[e], marker="+", color="saddlebrown", ms=10, zorder=3)
    z = world.front_points()[b]
    x = world.state[b]
    for i in range(world.N):
        c = COLORS[i % len(COLORS)]
        if trails is not None and len(trails[i]) > 1:
            tr = np.asarray(trails[i])
            ax.plot(tr[:, 0], tr[:, 1], color=c, lw=0.8, zorder=4)
            ax.plot(tr[:, 2], tr[:, 3], color="black", ls=":", lw=0.9, alpha=0.8, zorder=4)
        d = float(np.asarray(world.params.d)[i])
        ax.add_patch(Disc(tuple(x[i, :2]), d / 2, color=c, alpha=0.45, zorder=5))
        phi = x[i, 2]
        side = np.array([-np.sin(phi), np.cos(phi)]) * d * 0.3
        back = x[i, :2] - 0.3 * d * np.array([np.cos(phi), np.sin(phi)])
        ax.add_patch(Polygon([z[i], back + side, back - side], closed=True, color=c,
                             alpha=0.9, zorder=6))
        R, r_bar, r = _design_radii(world, i)
        ax.add_patch(Disc(tuple(z[i]), R, fill=False, ls="--", lw=0.8, color=c, zorder=7))
        ax.add_patch(Disc(tuple(z[i]), r_bar, fill=False, lw=0.6, color=c, zorder=7))
        ax.add_patch(Disc(tuple(z[i]), r, fill=False, lw=1.8, color=c, zorder=7))
        if show_estimates:
            est = world.est[b, i][world.sensed[b, i]]
            kinds = world.kind[world.neighbours[b, i][world.sensed[b, i]]]
            for e, kd in zip(est, kinds, strict=True):
                ax.plot(*e, marker="x", ms=5, color=c if kd == MOVING else "darkred", zorder=8)
    ax.set_title(f"t = {world.t[b]:.1f} s")


def _discs(ax: Axes, centres: np.ndarray, diameters: np.ndarray, color: object,
           alpha: float, zorder: int) -> None:
    """Discs of ``diameters`` [m] at ``centres`` ``(n, 2)`` [m], to scale, as one collection."""
    from matplotlib.collections import EllipseCollection

    if len(centres):
        ax.add_collection(EllipseCollection(
            diameters, diameters, np.zeros(len(centres)), units="xy", offsets=centres,
            offset_transform=ax.transData, facecolors=color, edgecolors="none", alpha=alpha,
            zorder=zorder))


def _draw_swarm(ax: Axes, world: World, b: int,
                trails: Sequence[np.ndarray | Sequence[tuple[float, float, float, float]]]
                | None,
                at_goal: np.ndarray | None) -> None:
    from matplotlib.collections import LineCollection

    N, M, P = world.N, world.M, world.P
    done = np.zeros(N, bool) if at_goal is None else np.asarray(at_goal, bool)
    colors = np.where(done, "tab:green", "tab:blue")
    pos = world.entity_positions()[b]
    _discs(ax, pos[N:N + M], world.diam[N:N + M], "lightcoral", 0.7, 2)
    _discs(ax, pos[N + M:N + M + P], world.diam[N + M:], "orange", 0.7, 2)
    goal = world.references()[0][b]
    ax.plot(goal[:, 0], goal[:, 1], ls="none", marker="x", ms=2, mew=0.5, color="0.45",
            zorder=3)
    if trails is not None:
        lines = [np.asarray(t)[:, :2] for t in trails]
        ax.add_collection(LineCollection(lines, colors=list(colors), linewidths=0.3, alpha=0.45,
                                         zorder=4))
    _discs(ax, world.state[b, :, :2], np.asarray(world.params.d, dtype=float) * np.ones(N),
           list(colors), 0.9, 5)
    ax.set_title(f"t = {world.t[b]:.1f} s" + (f": {int(done.sum())} of {N} at their set-points"
                                            if at_goal is not None else ""))


class Renderer:
    """Keeps trails and a figure for one world; ``render()`` returns an RGB frame or shows it."""

    def __init__(self, world: World, mode: str = "rgb_array", b: int = 0,
                 size: tuple[float, float] = (6.0, 6.0), dpi: int = 80) -> None:
        import matplotlib

        if mode == "rgb_array":
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=size, dpi=dpi)
            FigureCanvasAgg(self.fig)
        else:
            import matplotlib.pyplot as plt

            # On a machine without a display (a non-interactive backend such as Agg) the
            # frame is drawn but no window can open; nothing is raised or warned.
            self.interactive = matplotlib.get_backend().lower() not in ("agg", "pdf", "svg",
                                                                      "ps", "cairo")
            if self.interactive:
                plt.ion()
            self.fig = plt.figure(figsize=size, dpi=dpi)
        self.ax = self.fig.add_subplot(1, 1, 1)
        self.world, self.mode, self.b = world, mode, b
        self.reset()

    def reset(self) -> None:
        """Start the trails afresh (a new episode) from the current state."""
        self.trails: list[list[tuple[float, float, float, float]]] = [
            [] for _ in range(self.world.N)]
        self.record()

    def record(self) -> None:
        """Append the current front points and centroids [m] to the trails."""
        z = self.world.front_points()[self.b]
        c = self.world.state[self.b, :, :2]
        for i in range(self.world.N):
            self.trails[i].append((z[i, 0], z[i, 1], c[i, 0], c[i, 1]))

    def render(self) -> np.ndarray | None:
        """The frame as an ``(H, W, 3)`` uint8 RGB array (``"rgb_array"``), or drawn in the
        window (``"human"``: None)."""
        self.ax.clear()
        draw_world(self.ax, self.world, self.b, self.trails)
        self.fig.canvas.draw()
        if self.mode == "rgb_array":
            buf = np.asarray(self.fig.canvas.buffer_rgba())  # type: ignore[attr-defined]  # (Agg)
            return buf[..., :3].copy()
        if self.interactive:
            import matplotlib.pyplot as plt

            plt.pause(1e-3)
        return None

    def close(self) -> None:
        """Close the window (``"human"``)."""
        if self.mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self.fig)

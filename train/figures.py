"""What the commands' figures share: matplotlib without a display, the atomic PNG write with
readable text, and the trajectory panels of a recorded episode (``unicycle reproduce``,
``unicycle eval --trajectories``).

Readable: every figure is written at :data:`DPI` with no text below :data:`MIN_FONT` points,
its x tick labels turned when they would overlap, and cut to what it draws, legends
outside the axes included; the figures are at most :data:`MAX_WIDTH` inches wide.
"""

from __future__ import annotations

import io
import math
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .io import atomic_write_bytes
from .metrics import GOAL_REACH_RADII, reach_radius

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.legend import Legend
    from numpy import ndarray

    from unicycle_env.world import World

    from .rollout import Recording

__all__ = ["DPI", "MIN_FONT", "MAX_WIDTH", "pyplot", "save_png", "readable", "wrap",
           "legend_below",
           "trajectory_panels", "trajectory_figure", "world_legend", "learning_curves",
           "training_curves"]

DPI = 150
"""Dots per inch of the PNG figures [1/in]."""
MIN_FONT = 9.0
"""Smallest text of a figure [pt]."""
MAX_WIDTH = 12.0
"""Widest figure the commands make [in] (1800 px at :data:`DPI`)."""


def pyplot() -> Any:  # the module matplotlib.pyplot
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _layout(fig: Figure) -> None:
    with warnings.catch_warnings():  # a legend outside the axes: the saved box holds it
        warnings.simplefilter("ignore", UserWarning)
        fig.tight_layout()


def readable(fig: Figure) -> None:
    """No text of ``fig`` below :data:`MIN_FONT` points, and x tick labels that would overlap
    (or come closer than about a space) turned (anchored at their right end) by 30°, or 45° or
    90° where the ticks are too close for that, then laid out (``tight_layout``)."""
    from matplotlib.text import Text

    for ax in fig.axes:
        for which in ("x", "y"):
            axis = ax.xaxis if which == "x" else ax.yaxis
            sizes = [float(t.get_fontsize()) for t in axis.get_ticklabels(which="both")]
            if sizes and min(sizes) < MIN_FONT:
                ax.tick_params(axis=which, which="both", labelsize=MIN_FONT)
    for text in fig.findobj(Text):
        if float(text.get_fontsize()) < MIN_FONT:
            text.set_fontsize(MIN_FONT)
    _layout(fig)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]  # Agg's canvas
    turned = False
    for ax in fig.axes:
        labels = [t for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
        if not labels or labels[0].get_rotation() != 0:
            continue
        boxes = sorted((t.get_window_extent(renderer) for t in labels), key=lambda b: b.x0)
        gap = 0.6 * float(labels[0].get_fontsize()) * fig.dpi / 72  # about a space apart
        if any(a.x1 > b.x0 - gap for a, b in zip(boxes, boxes[1:], strict=False)):
            # Turned labels are parallel: they clear each other when the distance between
            # two ticks times sin(angle) exceeds a label's height (30°, else 45°, else 90°).
            centres = [0.5 * (b.x0 + b.x1) for b in boxes]
            spacing = min(b - a for a, b in zip(centres, centres[1:], strict=False))
            height = 1.15 * max(b.height for b in boxes)
            angle = next((a for a in (30, 45) if spacing * math.sin(math.radians(a)) >= height),
                         90)
            for t in labels:
                t.set_rotation(angle)
                t.set_horizontalalignment("right")
                t.set_rotation_mode("anchor")
            turned = True
    if turned:
        _layout(fig)


def save_png(fig: Figure, path: Path, dpi: int = DPI) -> None:
    """Make ``fig`` :func:`readable`, write it to ``path`` as a PNG atomically (cut to what it
    draws, legends outside the axes included) and close it."""
    plt = pyplot()
    readable(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def legend_below(fig: Figure, ax: Axes | None = None, ncol: int | None = None,
                 **kwargs: Any) -> Legend | None:
    """A figure legend of ``ax``'s labelled artists (default: every axes'), centred below the
    figure (the saved PNG is cut to include it), where it hides no data; ``ncol``: its columns
    (default: up to three)."""
    axes = fig.axes if ax is None else [ax]
    seen: dict = {}
    for a in axes:
        for handle, label in zip(*a.get_legend_handles_labels(), strict=True):
            seen.setdefault(label, handle)
    if not seen:
        return None
    return fig.legend(list(seen.values()), list(seen), loc="upper center",
                      bbox_to_anchor=(0.5, 0.0), ncol=ncol or min(3, len(seen)),
                      frameon=False, **kwargs)


def wrap(text: str, width: int = 20) -> str:
    """``text`` on lines of at most ``width`` characters (words kept whole), for tick labels,
    axis labels and legend entries."""
    import re
    import textwrap

    # a unit in brackets stays on one line ("[share of episodes]"): no-break spaces inside
    kept = re.sub(r"\[[^\]]*\]", lambda m: m.group(0).replace(" ", "\u00a0"), text)
    return "\n".join(textwrap.wrap(kept, width, break_long_words=False,
                                    break_on_hyphens=False)) or text


def world_legend(world: World, show_estimates: bool = True) -> list[Any]:
    """Legend entries of what :func:`unicycle_env.render.draw_world` draws of ``world``: each
    vehicle (its colour: body, front point, front-point trail; up to eight, then one entry),
    the centroid trails, the references, the obstacles and movers it has, the detection,
    conflict and avoidance circles and the sensed estimates."""
    import numpy as np
    from matplotlib.lines import Line2D

    from unicycle_env.render import COLORS, SWARM_VIEW

    handles: list[Any] = []
    if world.N > SWARM_VIEW:  # the swarm view
        handles = [Line2D([], [], color=c, lw=0.6, marker="o", ms=5, label=label)
                   for c, label in (("tab:blue", "vehicle on its way, and its trail"),
                                    ("tab:green", "vehicle at its set-point "
                                                  f"(‖z − z^d‖ < {GOAL_REACH_RADII:g} body "
                                                  "radii)"))]
        handles.append(Line2D([], [], color="0.45", marker="x", ls="none", ms=5,
                              label="set-point"))
        return handles + _entity_patches(world, 0.7)
    if world.N <= 8:
        for i in range(world.N):
            handles.append(Line2D([], [], color=COLORS[i % len(COLORS)], lw=0.8, marker="o",
                                  ms=7, alpha=0.8, label=f"vehicle {i + 1} and its trail"))
    else:
        handles.append(Line2D([], [], color="tab:blue", lw=0.8, marker="o", ms=7, alpha=0.8,
                              label=f"vehicles 1-{world.N} (a colour each) and their trails"))
    handles.append(Line2D([], [], color="black", ls=":", lw=0.9, alpha=0.8,
                          label="centroid trail"))
    handles.append(Line2D([], [], color="gray", lw=4, alpha=0.35, label="reference"))
    if not np.all(np.any(np.asarray(world.ref["amp"][0]).reshape(world.N, -1) != 0, axis=1)):
        handles.append(Line2D([], [], color="gray", marker="x", ls="none", ms=8,
                              label="set-point"))
    handles += _entity_patches(world, 0.6)
    handles += [Line2D([], [], color="gray", lw=0.8, ls="--", label="detection radius R"),
                Line2D([], [], color="gray", lw=0.6, label="conflict radius r̄"),
                Line2D([], [], color="gray", lw=1.8, label="avoidance radius r")]
    if show_estimates:
        handles.append(Line2D([], [], color="darkred", marker="x", ls="none", ms=6,
                              label="sensed estimate"))
    return handles


def _entity_patches(world: World, alpha: float) -> list[Any]:
    """Legend patches of the obstacles and movers ``world`` has, drawn at ``alpha``."""
    from matplotlib.patches import Patch

    return ([Patch(color="lightcoral", alpha=alpha, label="obstacle")] * bool(world.M)
            + [Patch(color="orange", alpha=alpha, label="mover (non-cooperative)")]
            * bool(world.P))


def at_set_point(world: World, b: int = 0) -> ndarray:
    """``(N,)`` the vehicles of world ``b`` within their
    :func:`~unicycle_env.train.metrics.reach_radius` of their references now."""
    import numpy as np

    z, goal = world.front_points()[b], world.references()[0][b]
    return np.linalg.norm(z - goal, axis=-1) < reach_radius(world)


def trajectory_figure(rec: Recording, title: str | None = None) -> Figure:
    """The figure of :func:`trajectory_panels` (not saved): up to four snapshot panels and,
    below them, a legend of what they draw (:func:`world_legend`)."""
    from unicycle_env.render import draw_world

    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 10))
    for ax, (snap_world, trails) in zip(axes.ravel(), rec.snapshots, strict=False):
        draw_world(ax, snap_world, 0, trails, show_estimates=True,
                   at_goal=at_set_point(snap_world))
    for ax in axes.ravel()[len(rec.snapshots):]:
        ax.set_visible(False)
    if rec.snapshots:
        handles = world_legend(rec.snapshots[0][0])
        fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0),
                   ncol=min(4, len(handles)), fontsize=MIN_FONT + 1, frameon=False)
    if title:
        fig.suptitle(title)
    return fig


def trajectory_panels(rec: Recording, path: Path, title: str | None = None) -> None:
    """The recorded episode's snapshots (:class:`unicycle_env.train.rollout.Recording`, up to four)
    as the paper draws them: bodies, front-point trails, the detection, conflict and avoidance
    circles and the estimates (:func:`unicycle_env.render.draw_world`), with a legend."""
    save_png(trajectory_figure(rec, title), path)


def learning_curves(curves: dict, path: Path, title: str | None = None,
                    xlabel: str = "frames [millions of world steps]") -> None:
    """Mean episode return [-] against frames (world steps, millions; ``xlabel`` names another
    unit, such as an SB3 run's timesteps) of one or more training runs (``{label: {"frames":
    [...], "episode_return": [...]}}``, a run's ``curve.json``)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for label, curve in curves.items():
        ax.plot([f / 1e6 for f in curve["frames"]], curve["episode_return"], lw=1.2, label=label)
    ax.set_xlabel("frames [millions of world steps]")
    ax.set_ylabel("mean episode return (training reward)")
    ax.grid(alpha=0.3)
    ax.legend(title="algorithm" if len(curves) > 1 else None)
    if title:
        ax.set_title(title, fontsize=10)
    save_png(fig, path)


def training_curves(curve: dict, path: Path, title: str | None = None,
                    window: int = 1) -> None:
    """The learning curve of an SB3 run (its ``curve.json``) in three panels against timesteps
    (millions of agent steps): the mean episode return of the last 100 episodes (the training
    reward), the rollout's mean tracking error [m], and its shield intervention and cost rates
    [%]; each drawn thin as recorded and, with ``window`` > 1, thick as a running mean over
    ``window`` points. A rollout sees every world at one stretch of its episode, so its means
    rise and fall with the episodes' phase (periodically, with one episode's length, however
    the worlds are staggered): a window of one episode's rollouts shows the trend. With
    ``--stagger`` the first episodes are cut short at random, so the return starts high and
    falls while the episodes reach their full length: read the tracking error."""
    import numpy as np

    plt = pyplot()
    x = np.array(curve["frames"], dtype=float) / 1e6
    series = [("mean episode return", [("return", curve["episode_return"])]),
              ("tracking error [m]", [("tracking error", curve["tracking_error"])]),
              ("share of steps [%]", [("intervention", [100 * v for v in curve["shield_active"]]),
                                      ("cost", [100 * v for v in curve["cost"]])])]
    fig, axes = plt.subplots(1, 3, figsize=(MAX_WIDTH, 3.4))
    w = max(1, min(int(window), len(x)))
    for ax, (ylabel, lines) in zip(axes, series, strict=True):
        for label, y in lines:
            y = np.asarray(y, dtype=float)
            base = ax.plot(x, y, lw=0.8, alpha=0.45 if w > 1 else 1.0, label=label)[0]
            if w > 1:
                smooth = np.convolve(y, np.ones(w) / w, mode="valid")
                ax.plot(x[w - 1:], smooth, lw=2.0, color=base.get_color())
        ax.set_ylabel(ylabel)
        ax.set_xlabel("timesteps [millions]")
        ax.grid(alpha=0.3)
    axes[2].legend()
    if title:
        fig.suptitle(title, fontsize=10)
    save_png(fig, path)

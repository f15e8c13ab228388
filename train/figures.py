"""What the commands' figures share: matplotlib without a display, the atomic PNG write, and
the trajectory panels of a recorded episode (``unicycle reproduce``, ``unicycle eval
--trajectories``)."""

from __future__ import annotations

import io
from pathlib import Path

from .io import atomic_write_bytes

__all__ = ["pyplot", "save_png", "trajectory_panels"]


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: Path, dpi: int = 110) -> None:
    """Lay out ``fig``, write it to ``path`` as a PNG atomically and close it."""
    plt = pyplot()
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def trajectory_panels(rec, path: Path, title: str | None = None) -> None:
    """The recorded episode's snapshots (:class:`train.rollout.Recording`, up to four) as the
    paper draws them: bodies, front-point trails, the detection, conflict and avoidance circles
    and the estimates (:func:`unicycle_env.render.draw_world`)."""
    from unicycle_env.render import draw_world

    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 10))
    for ax, (snap_world, trails) in zip(axes.ravel(), rec.snapshots, strict=False):
        draw_world(ax, snap_world, 0, trails, show_estimates=True)
    if title:
        fig.suptitle(title)
    save_png(fig, path)


def learning_curves(curves: dict, path: Path, title: str | None = None) -> None:
    """Mean episode return [-] against frames (world steps, millions) of one or more training
    runs (``{label: {"frames": [...], "episode_return": [...]}}``, a run's ``curve.json``)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for label, curve in curves.items():
        ax.plot([f / 1e6 for f in curve["frames"]], curve["episode_return"], lw=1.2, label=label)
    ax.set_xlabel("frames [millions of world steps]")
    ax.set_ylabel("mean episode return (training reward)")
    ax.grid(alpha=0.3)
    if len(curves) > 1:
        ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    save_png(fig, path)

"""Batched episodes of any policy on any scenario, shield on or off, with per-episode metrics.

One :class:`~unicycle_env.world.World` of B episodes steps them together; the policy acts for
every vehicle from the observations of :class:`~unicycle_env.observations.ObservationLayout`
(the same rows the envs return). With ``shield=True`` the scenario's shielding vehicles run the
avoidance law through :meth:`World.shield_actions`, the same function the wrappers call.

Metrics per episode and vehicle (true positions, for measurement only):

* ``collision``: the bodies touched (the episode then ends).
* ``violation``: some step had a distance ‖z_i − z_e^c‖ inside the avoidance radius r.
* ``min_margin``: min over time and entities of ‖z_i − z_e^c‖ − r [m].
* ``tracking_rmse``: RMS of ‖z − z^d‖ over the steps with nothing sensed within R [m].
* ``intervention_rate``: share of steps on which the shield acted.
* ``peak_torque_ratio``: max |τ|/M over the episode of the wheel torques the controller asked
  for (before saturation at ±M, so > 1 means the torque limit was hit).
* ``deadlock``: stalled — ‖ż‖ < 0.01 m/s while ‖z − z^d‖ > 0.3 m — for 10 s without a break.
* ``unsafe``: a collision or a violation.
* ``success``: no collision, no violation and no deadlock.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from unicycle_env.observations import ObservationLayout
from unicycle_env.world import World

from .progress import Progress

__all__ = ["METRICS", "DEADLOCK_SPEED", "DEADLOCK_ERROR", "DEADLOCK_TIME", "Recording",
           "run_episodes"]

DEADLOCK_SPEED = 0.01
"""Front-point speed [m/s] below which a vehicle counts as stalled."""
DEADLOCK_ERROR = 0.3
"""Tracking error [m] above which a stalled vehicle counts as far from its reference."""
DEADLOCK_TIME = 10.0
"""Stall time [s] that makes a deadlock."""

METRICS = ("collision", "violation", "min_margin", "tracking_rmse", "intervention_rate",
           "peak_torque_ratio", "deadlock", "unsafe", "success", "return", "steps")


@dataclasses.dataclass
class Recording:
    """Time series of world 0 (``record=True``): arrays with a leading time axis."""

    t: list = dataclasses.field(default_factory=list)
    z: list = dataclasses.field(default_factory=list)
    centroid: list = dataclasses.field(default_factory=list)
    phi: list = dataclasses.field(default_factory=list)
    error: list = dataclasses.field(default_factory=list)
    torques: list = dataclasses.field(default_factory=list)
    distance: list = dataclasses.field(default_factory=list)
    active: list = dataclasses.field(default_factory=list)
    sensed: list = dataclasses.field(default_factory=list)
    snapshots: list = dataclasses.field(default_factory=list)

    def append(self, w: World, out: dict | None) -> None:
        self.t.append(float(w.t[0]))
        self.z.append(w.front_points()[0].copy())
        self.centroid.append(w.state[0, :, :2].copy())
        self.phi.append(w.state[0, :, 2].copy())
        self.error.append(np.linalg.norm(w.front_points()[0] - w.references()[0][0], axis=-1))
        self.torques.append(np.zeros((w.N, 2)) if out is None else out["torques"][0].copy())
        off = np.linalg.norm(w.true_offsets()[0], axis=-1)
        self.distance.append(np.where(w.not_self, off, np.inf))
        self.active.append(np.zeros(w.N, bool) if out is None else out["shield_active"][0].copy())
        self.sensed.append(w.sensed[0].any(axis=-1).copy())

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)
                if f.name != "snapshots"}


def run_episodes(scenario, policy, *, shield: bool, episodes: int, seed: int, batch: int = 16,
                 max_steps: int | None = None, action_type: str = "acceleration",
                 control_dt: float = 0.02, substeps: int = 4, rule: str = "most_urgent",
                 n_neighbours: int = 4, record: bool = False, snapshot_times=(),
                 progress: Progress | None = None, first_batch: int = 0,
                 on_batch=None, agents: str = "all") -> tuple[list[dict], Recording | None]:
    """Play ``episodes`` episodes in batches of ``batch`` and return one row per episode and
    vehicle (see the module docstring), plus a :class:`Recording` of episode 0 if ``record``.

    Batch c draws its episodes from ``default_rng([seed, c])``, so shield on and off see the
    same episodes, and a run resumed at ``first_batch`` continues as if never stopped.
    ``on_batch(c, rows)`` is called after each batch (for checkpoints). ``agents="ego"`` (a
    policy trained on the single env) drives vehicle 0 only: the others run law (10) with their
    scenario shields, as in ``Tracking-v0``, and the rows are vehicle 0's.
    """
    if agents not in ("all", "ego"):
        raise ValueError(f"agents must be 'all' or 'ego', got {agents!r}")
    if episodes < 1 or int(episodes) != episodes:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if batch < 1 or int(batch) != batch:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    if max_steps is not None and (max_steps < 1 or int(max_steps) != max_steps):
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    rows: list[dict] = []
    recording = Recording() if record else None
    n_batches = math.ceil(episodes / batch)
    for c in range(first_batch, n_batches):
        size = min(batch, episodes - c * batch)
        w = World(scenario, size, control_dt=control_dt, substeps=substeps, rule=rule)
        layout = ObservationLayout(w, n_neighbours)
        flags = w.shield.copy() if shield else np.zeros(w.N, dtype=bool)
        torque = np.full(w.N, action_type == "wheel_torque")
        background = None
        if agents == "ego":  # as Tracking-v0: the others keep their scenario shields
            flags = w.shield.copy()
            flags[0] = bool(shield)
            torque[1:] = False
            background = np.arange(w.N) != 0
        rng = np.random.default_rng([seed, c])
        w.reset(rng)
        steps = (int(round(w.template.duration / w.dt)) if max_steps is None
                 else int(max_steps))
        new = _play(w, layout, policy, flags, torque, rng, steps, c * batch,
                    recording if c == 0 else None, snapshot_times, progress, background)
        rows += [r for r in new if agents == "all" or r["agent"] == 0]
        if on_batch is not None:
            on_batch(c, rows)
    return rows, recording


def _play(w: World, layout, policy, flags, torque, rng, steps, first_episode, recording,
          snapshot_times, progress, background=None) -> list[dict]:
    import copy

    B, N = w.B, w.N
    alive = np.ones(B, dtype=bool)
    collision = np.zeros((B, N), bool)
    violation = np.zeros((B, N), bool)
    min_margin = np.full((B, N), np.inf)
    sq, cnt = np.zeros((B, N)), np.zeros((B, N))
    active_n = np.zeros((B, N))
    peak = np.zeros((B, N))
    stall, deadlock = np.zeros((B, N)), np.zeros((B, N), bool)
    ret = np.zeros((B, N))
    n_steps = np.zeros(B, dtype=int)
    M = np.asarray(w.params.M, dtype=float)
    snaps = sorted(snapshot_times)
    if recording is not None:
        recording.append(w, None)
    obs = layout.build()
    for _ in range(steps):
        action, _ = policy.predict(obs.reshape(B * N, -1), deterministic=True)
        action = np.clip(np.asarray(action, dtype=float).reshape(B, N, 2), -1.0, 1.0)
        out = w.step(action, rng, torque=torque, shield=flags, background=background)
        terms = w.rewards(out)
        live = alive[:, None]
        collision |= out["contact"] & live
        violation |= out["cost"] & live
        min_margin = np.where(live, np.minimum(min_margin, out["margin"]), min_margin)
        free = live & ~w.sensed.any(axis=-1)
        sq += np.where(free, out["tracking_error"] ** 2, 0.0)
        cnt += free
        active_n += out["shield_active"] & live
        peak = np.where(live, np.maximum(peak, np.abs(out["requested_torques"]).max(-1) / M),
                        peak)
        speed = np.linalg.norm(w.front_velocities(), axis=-1)
        stalled = (speed < DEADLOCK_SPEED) & (out["tracking_error"] > DEADLOCK_ERROR)
        stall = np.where(stalled & live, stall + w.dt, 0.0)
        deadlock |= stall >= DEADLOCK_TIME - 1e-9
        ret += np.where(live, sum(terms.values()), 0.0)
        n_steps += alive
        if recording is not None and alive[0]:
            recording.append(w, out)
            while snaps and w.t[0] >= snaps[0] - 1e-9:
                recording.snapshots.append((copy.deepcopy(w), [list(map(tuple, np.c_[
                    np.asarray(recording.z)[:, i], np.asarray(recording.centroid)[:, i]]))
                    for i in range(N)]))
                snaps.pop(0)
        done = (out["contact"] | out["out_of_arena"] | out["overspeed"]).any(axis=-1)
        alive &= ~done
        if progress is not None:
            progress.advance_steps(1)
        if not alive.any():
            break
        obs = layout.build()
    rows = []
    for b in range(B):
        for i in range(N):
            rmse = math.sqrt(sq[b, i] / cnt[b, i]) if cnt[b, i] else float("nan")
            rows.append({
                "episode": first_episode + b, "agent": i,
                "collision": bool(collision[b, i]), "violation": bool(violation[b, i]),
                "min_margin": float(min_margin[b, i]), "tracking_rmse": rmse,
                "intervention_rate": float(active_n[b, i] / max(n_steps[b], 1)),
                "peak_torque_ratio": float(peak[b, i]), "deadlock": bool(deadlock[b, i]),
                "unsafe": bool(collision[b, i] or violation[b, i]),
                "success": bool(not collision[b, i] and not violation[b, i]
                                and not deadlock[b, i]),
                "return": float(ret[b, i]), "steps": int(n_steps[b])})
    if progress is not None:
        progress.advance_episodes(B)
    return rows

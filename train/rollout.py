"""Batched episodes of any policy on any scenario, shield on or off, with per-episode metrics.

One :class:`~unicycle_env.world.World` of B episodes steps them together; the policy acts for
every vehicle from the observations of :class:`~unicycle_env.world.observations.ObservationLayout`
(the same rows the envs return). Who shields follows the rule of every entry point
(:func:`unicycle_env.world.who_shields`): with ``agents="all"`` the policy drives every vehicle,
as ``multi_v0``; with ``agents="ego"`` vehicle 0, as ``Tracking-v0``.

Each row holds one episode and vehicle: ``episode``, ``agent`` and every metric registered in
:mod:`unicycle_env.train.metrics` when the run starts (true positions, for measurement only): today
``collision``, ``violation``, ``min_margin``, ``tracking_rmse``, ``intervention_rate``,
``peak_torque_ratio``, ``deadlock``, ``unsafe``, ``success``, ``return`` and ``steps``, defined
there. :func:`_play` steps the world and hands every step's output to the metrics; the only
state it keeps itself is which episodes still run (an episode ends at a contact, on leaving
the arena or at overspeed; a scenario with ``until_horizon``, such as ``goals``, runs every
episode to its horizon, as GCBF+'s evaluation does, and each vehicle's contacts and exits are
its own).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from unicycle_env.world import StepSwitches, World, scenario_flags, who_shields
from unicycle_env.world.columns import StepOutput
from unicycle_env.world.observations import ObservationLayout

from .metrics import (
    DEADLOCK_ERROR,
    DEADLOCK_PROGRESS,
    DEADLOCK_TIME,
    METRICS,
    Metric,
    MetricSet,
    metrics,
)
from .progress import Counter, Progress

if TYPE_CHECKING:
    from unicycle_env.agents.base import Policy
    from unicycle_env.safety.base import ShieldSpec
    from unicycle_env.scenarios.base import ScenarioFamily

__all__ = ["METRICS", "DEADLOCK_PROGRESS", "DEADLOCK_ERROR", "DEADLOCK_TIME", "Recording",
           "RECORDED_PAIRS", "TRAIL_POINTS", "TRAIL_BUDGET", "MAX_EPISODE_STEPS",
           "bounded_steps",
           "episode_steps", "run_episodes"]


RECORDED_PAIRS = 65_536
"""Largest world (vehicles × entities) whose every series a :class:`Recording` keeps."""

TRAIL_POINTS = 5_000
"""Most points of one vehicle's trail in a snapshot (longer trails are thinned evenly)."""

TRAIL_BUDGET = 2_000_000
"""Most trail points of one snapshot over all its vehicles (a swarm's trails are thinner)."""


@dataclasses.dataclass
class Recording:
    """Time series of world 0 (``record=True``): arrays with a leading time axis.

    Every series is kept for worlds of at most :data:`RECORDED_PAIRS` vehicle–entity pairs
    (every paper scenario; ``distance`` ``(T, N, E)`` is every vehicle's distance to every
    entity [m]); a swarm's recording keeps ``t``, ``z`` and ``centroid`` only (the trails of
    its snapshots), the others empty (N·E numbers per step would not fit). A snapshot keeps a
    copy of the world and each vehicle's trail so far, ``(k, 4)`` arrays of front point and
    centroid [m], thinned evenly to at most :data:`TRAIL_POINTS` points (and
    :data:`TRAIL_BUDGET` over the vehicles), the last point kept.
    """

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

    def append(self, w: World, out: StepOutput | None) -> None:
        """Record world 0 now (``out``: the step's output; None at the reset)."""
        self.t.append(float(w.t[0]))
        self.z.append(w.front_points()[0].copy())
        self.centroid.append(w.state[0, :, :2].copy())
        if w.N * w.E > RECORDED_PAIRS:  # a swarm: the trails only
            return
        self.phi.append(w.state[0, :, 2].copy())
        self.error.append(np.linalg.norm(w.front_points()[0] - w.references()[0][0], axis=-1))
        self.torques.append(np.zeros((w.N, 2)) if out is None else out["torques"][0].copy())
        off = np.linalg.norm(w.true_offsets()[0], axis=-1)
        self.distance.append(np.where(w.not_self(), off, np.inf))
        self.active.append(np.zeros(w.N, bool) if out is None else out["shield_active"][0].copy())
        self.sensed.append(w.sensed[0].any(axis=-1).copy())

    def arrays(self) -> dict[str, np.ndarray]:
        """Every series (not the snapshots) as an array, time first."""
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)
                if f.name != "snapshots"}


def _trails(recording: Recording) -> list[np.ndarray]:
    """Each vehicle's trail so far, a ``(k, 4)`` array of ``(z_x, z_y, x, y)`` [m], thinned
    evenly to at most :data:`TRAIL_POINTS` points and :data:`TRAIL_BUDGET` over the vehicles
    (the last point kept)."""
    z, c = np.asarray(recording.z), np.asarray(recording.centroid)
    n = max(2, min(TRAIL_POINTS, TRAIL_BUDGET // max(z.shape[1], 1)))
    keep = np.unique(np.r_[np.linspace(0, len(z) - 1, min(len(z), n)).astype(int), len(z) - 1])
    both = np.concatenate([z[keep], c[keep]], axis=-1)  # (k, N, 4)
    return [both[:, i].copy() for i in range(z.shape[1])]


MAX_EPISODE_STEPS = 10_000_000
"""Most control periods of one episode (55 simulated hours at the paper's 0.02 s; the longest
built-in episode, ``goals`` N = 1,024 4× sparser, is about 10⁵)."""


def episode_steps(duration: float, control_dt: float, max_steps: int | None = None) -> int:
    """Control periods an episode runs: ``max_steps``, else the scenario's ``duration`` [s] in
    whole periods of ``control_dt`` [s]; ``ValueError`` above :data:`MAX_EPISODE_STEPS`."""
    if max_steps is not None:
        return int(bounded_steps(int(max_steps), None, control_dt))
    return int(round(bounded_steps(duration / control_dt, duration, control_dt)))


def bounded_steps(steps: float, duration: float | None, control_dt: float) -> float:
    """``steps`` (a count of control periods, possibly fractional or infinite before it is
    rounded) if at most :data:`MAX_EPISODE_STEPS`, else a ``ValueError`` naming the episode's
    ``duration`` [s] (None: ``max_steps`` gave the count) and ``control_dt`` [s]."""
    if not steps <= MAX_EPISODE_STEPS + 0.5:  # (inf and NaN too: a subnormal control_dt)
        what = ("max_steps" if duration is None
                else f"an episode of {duration:g} s at control_dt = {control_dt:g} s")
        count = f"{int(steps):,}" if math.isfinite(steps) and steps < 1e15 else f"{steps:.3g}"
        raise ValueError(f"{what} is {count} control periods, more than "
                         f"MAX_EPISODE_STEPS = {MAX_EPISODE_STEPS:,}; use a larger control_dt "
                         "or a shorter episode")
    return steps


def run_episodes(scenario: ScenarioFamily, policy: Policy, *, shield: ShieldSpec,
                 episodes: int, seed: int, batch: int = 16,
                 max_steps: int | None = None, action_type: str = "acceleration",
                 control_dt: float = 0.02, substeps: int = 4, rule: str = "most_urgent",
                 n_neighbours: int = 4, record: bool = False,
                 snapshot_times: Sequence[float] = (),
                 progress: Progress | Counter | None = None, first_batch: int = 0,
                 on_batch: Callable[[int, list[dict]], object] | None = None,
                 agents: str = "all", timing: dict | None = None,
                 stop_batch: int | None = None,
                 on_step: Callable[[int, World, np.ndarray], object] | None = None,
                 ) -> tuple[list[dict], Recording | None]:
    """Play ``episodes`` episodes in batches of ``batch`` and return one row per episode and
    vehicle (see the module docstring), plus a :class:`Recording` of episode 0 if ``record``.

    Batch c draws its episodes from ``default_rng([seed, c])``, and a policy with a
    ``reseed(c)`` method (:class:`unicycle_env.agents.base.RandomPolicy`) is reseeded with c before
    it, so shield on and off see the same episodes, a batch's rows depend on the run's seed and c
    alone, and a run resumed at ``first_batch`` continues as if never stopped. A policy with an
    ``on_reset(world)`` method (the navigation rule of :mod:`unicycle_env.agents.navigate`) is
    given each batch's World after its reset, before its first action. The batches
    played are ``first_batch`` up to ``stop_batch`` (excluded; default: all), so one batch can
    be played anywhere (a work unit of :mod:`unicycle_env.train.distributed`).
    ``on_batch(c, rows)`` is called after each batch (for checkpoints). ``agents="ego"`` (a
    policy trained on the single env) drives vehicle 0 only: the others run law (10) with their
    scenario shields, as in ``Tracking-v0``, and the rows are vehicle 0's.

    ``shield`` is the safety filter of the scenario's shielding vehicles
    (:func:`unicycle_env.safety.base.make_filter`: ``True``/``"avoidance"``, ``False``/``"none"``, a
    registered name or an instance); with ``agents="ego"`` it is vehicle 0's, and the others
    shield with it too (with the paper's law when it is ``"none"``), as in ``Tracking-v0``.

    ``timing``, a dict, accumulates the stepping cost of the batches played: ``"seconds"``,
    the wall time [s] of their stepping loops (observations, the policy, the world's step with
    the filter, the metrics; not building or resetting the world, and not each batch's first
    control period, which loads the compiled kernels), and ``"steps"``, the control periods
    timed × episodes in the batch [-] (a batch steps until its last episode ends, finished
    episodes included), so ``seconds / steps`` is the wall time of one environment step of
    one episode. It is updated before ``on_batch`` is called. A measurement: it varies with
    the machine and its load, and is never part of a row.

    ``progress`` (a :class:`~unicycle_env.train.progress.Progress` or anything with its
    ``advance_steps`` and ``advance_episodes``) counts B steps per control period of a batch of
    B episodes and the batch's episodes when it ends. ``on_step(c, world, running)`` is called
    after each batch's reset and after each of its steps, ``running`` the episodes still
    running after that step (those that ended at it are not): a video of one episode
    (:mod:`unicycle_env.train.video`) draws its frames from it.
    """
    if agents not in ("all", "ego"):
        raise ValueError(f"agents must be 'all' or 'ego', got {agents!r}")
    if episodes < 1 or int(episodes) != episodes:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if batch < 1 or int(batch) != batch:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    if max_steps is not None and (max_steps < 1 or int(max_steps) != max_steps):
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    team = getattr(policy, "team_size", None)  # a policy with one set of weights per agent
    if team is not None:
        n = len(scenario.sample(np.random.default_rng(0)).agents)
        if agents != "all" or n != team:
            raise ValueError(f"the policy has its own parameters for each of {team} agents; "
                             f"it drives scenarios of {team} vehicles, all of them (agents="
                             f"'all'), got {n} vehicles with agents={agents!r}")
    flags = scenario_flags(scenario)
    learners = np.ones(len(flags), bool) if agents == "all" else np.arange(len(flags)) == 0
    shielding = who_shields(flags, shield, learners)
    rows: list[dict] = []
    selected = metrics()  # the registry as the run starts: every batch has the same columns
    recording = Recording() if record else None
    n_batches = math.ceil(episodes / batch)
    reseed = getattr(policy, "reseed", None)
    on_reset = getattr(policy, "on_reset", None)
    for c in range(first_batch, n_batches if stop_batch is None else min(stop_batch, n_batches)):
        if reseed is not None:
            reseed(c)
        size = min(batch, episodes - c * batch)
        w = World(scenario, size, control_dt=control_dt, substeps=substeps, rule=rule,
                  shield=shielding.filter, shielded_agents=shielding.on)
        layout = ObservationLayout(w, n_neighbours)
        switches = w.switches(torque=learners & (action_type == "wheel_torque"),
                              shielded=shielding.flags(shielding.learners_shield),
                              background=~learners)
        rng = np.random.default_rng([seed, c])
        w.reset(rng)
        if on_reset is not None:  # a policy that plans on the static map (agents.navigate)
            on_reset(w)
        steps = episode_steps(w.template.duration, w.dt, max_steps)
        new = _play(w, layout, policy, switches, rng, steps, c * batch,
                    recording if c == 0 else None, snapshot_times, progress,
                    metrics=selected, timing=timing,
                    on_step=None if on_step is None else functools.partial(on_step, c))
        rows += [r for r in new if agents == "all" or r["agent"] == 0]
        if on_batch is not None:
            on_batch(c, rows)
    return rows, recording


def _play(w: World, layout: ObservationLayout, policy: Policy, switches: StepSwitches,
          rng: np.random.Generator, steps: int, first_episode: int,
          recording: Recording | None, snapshot_times: Sequence[float],
          progress: Progress | Counter | None, metrics: Sequence[Metric] | None = None,
          timing: dict | None = None,
          on_step: Callable[[World, np.ndarray], object] | None = None) -> list[dict]:
    """Step the batch ``w`` for at most ``steps`` control periods (each world until its episode
    ends) and return its rows: one per episode and vehicle with every metric of ``metrics``
    (default: the registered ones). ``timing`` (a dict) accumulates the loop's wall time and
    steps × B (see :func:`run_episodes`)."""
    import copy
    import time

    B, N = w.B, w.N
    alive = np.ones(B, dtype=bool)
    ends = not getattr(w.template, "until_horizon", False)  # an episode ends at a termination
    tracked = MetricSet(w, metrics)
    snaps = sorted(snapshot_times)
    if recording is not None:
        recording.append(w, None)
    if on_step is not None:
        on_step(w, alive.copy())
    start, stepped = None, 0  # timed from the end of the first step (kernels loaded by then)
    state = None
    obs = layout.build()
    for _ in range(steps):
        if stepped == 1:
            start = time.perf_counter()
        stepped += 1
        # SB3's recurrent convention: the policy's state is carried, episodes start together.
        action, state = policy.predict(obs.reshape(B * N, -1), state=state,
                                       episode_start=np.full(B * N, stepped == 1),
                                       deterministic=True)
        action = np.asarray(action, dtype=float).reshape(B, N, 2)  # the world clips it
        out = w.step(action, rng, switches=switches, layout=layout)
        tracked.update(out, w, alive[:, None])
        done = out.terminated.any(axis=-1) & ends  # (GCBF+'s protocol: to the horizon)
        if recording is not None and alive[0]:
            recording.append(w, out)
            # Snapshots at their times; when episode 0 ends first (a contact, or the last
            # step), one more at its end, so the figure shows how it ended.
            last = bool(done[0]) or stepped == steps  # type: ignore[index]  # (numpy: any(axis))
            while snaps and (w.t[0] >= snaps[0] - 1e-9 or last):
                recording.snapshots.append((copy.deepcopy(w), _trails(recording)))
                snaps = [] if w.t[0] < snaps[0] - 1e-9 else snaps[1:]
        alive &= ~done
        if on_step is not None:
            on_step(w, alive.copy())
        if progress is not None:
            progress.advance_steps(B)
        if not alive.any():
            break
        assert out.obs is not None  # (the step was given the layout)
        obs = out.obs
    if timing is not None:
        timed = 0.0 if start is None else time.perf_counter() - start
        timing["seconds"] = timing.get("seconds", 0.0) + timed
        timing["steps"] = timing.get("steps", 0) + max(stepped - 1, 0) * B
    rows = tracked.rows(first_episode)
    if progress is not None:
        progress.advance_episodes(B)
    return rows

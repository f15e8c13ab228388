"""``unicycle bench``: our step times side by side with Pendulum-v1, MPE2 and VMAS.

Installs nothing: peers come from the optional extra ``bench``
(``pip install -c constraints.txt -e .[bench]``: mpe2, vmas); a missing peer is skipped with
a line saying so. Each comparison alternates ours and the peer in the same process
(``--repeats`` rounds after a warm-up; items 1 and 2, whose rounds last tens of milliseconds,
three times as many) and reports medians and min–max. Actions
are pre-generated random actions on both sides. Each item is announced on stderr as it starts
(``bench [k/10] ...: started``) and its result printed there when it is done.

1. single env step: ``gym.make("unicycle_env/Tracking-v0")`` on a bench scenario with one
   obstacle in range, sensing with delay and noise, shield on — against ``Pendulum-v1``;
2. multi env, N = 3, shield on (``crossing``), agent-steps/s — against MPE2 ``simple_spread``
   (``simple_spread_v3``, or ``simple_spread_v4`` from mpe2 1.2 on; an installed mpe2 that offers
   neither is an error, not a skip);
3. batched engine, 4 agents (``crossing``), B in {1, 1024, 8192}, agent-steps/s — against VMAS
   ``navigation`` with every agent on ``DiffDrive(rk4)``, CPU;
4. shield on / off, sensing delay (0.5 s) on / off, and the CBF-QP filter (``cbf-qp``) against
   the paper's law in the batched engine (B = 1024, N = 4), the last in conflict: every vehicle
   on law (10) driven into the centre of ``crossing`` first, so that the filters act (the
   share of vehicle-steps where they did is reported);
5. one world with N in {4, 16, 64, 256}: time per agent-step; swarms: one world of N in
   {64, 1024, 4096} vehicles under random actions and in ``goals`` (law (10) + the paper's
   law, GCBF+'s density): time per agent-step, agent-steps/s, the world's memory;
   and a user's safety filter against the built-in paper's law: an empty subclass of
   :class:`~unicycle_env.safety.avoidance_filter.AvoidanceFilter` and a Python filter that returns
   u°, in the single env of item 1 and in one World of B = 1024 × 4 vehicles (item 4's);
   and the cold start: the first step of item 1's env in a fresh process (two processes in a
   row: the second loads the compiled kernels from numba's on-disk cache);
6. SB3 PPO fps on ``Tracking-v0`` against PPO on ``Pendulum-v1`` (DummyVecEnv × 8,
   n_steps 256), and, reported beside it, PPO on our own batched SB3 VecEnv (8 worlds, the
   path of ``unicycle train``) and PPO on a free env with ``Tracking-v0``'s spaces (its step
   returns zeros at no cost): that one's fps over Pendulum's is the most any env with our
   spaces can reach (PPO's networks and updates on a 32-d observation and a 2-d action cost
   more than on Pendulum's 3-d and 1-d), and 1 − ours / free is the share our env's own cost
   takes of a PPO run. PPO runs its own rounds (3, or 1 with ``--quick``), not ``--repeats``.

Writes ``DIR/bench.json`` (raw figures, ``"ratios"``, the options as ``"args"`` and a sha256 of
its content) and ``DIR/bench.md`` atomically. ``--out`` is checked before any work and before a
peer is imported: it must be, or be creatable as, a writable folder, and must not hold another
run's outputs (a ``bench.json`` of other options, or outputs that record none) unless
``--overwrite``, which deletes them; the same options into the same folder measure again.
Errors are one line on stderr with exit status 2.
"""

from __future__ import annotations

import importlib.metadata as md
import math
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ._args import check_count, make_parser, run_cli
from .io import atomic_write_json, atomic_write_text, claim_out, run_record
from .progress import duration, write

if TYPE_CHECKING:
    from unicycle_env.scenarios import Scenario

__all__ = ["bench_scenario", "OUTPUTS", "main"]

OUTPUTS = ("bench.json", "bench.md")
"""The files a bench run writes into its ``--out``."""

RATIO_KEYS = ("single_vs_pendulum", "multi_vs_mpe2", "batched_vs_vmas_1", "batched_vs_vmas_1024",
              "batched_vs_vmas_8192", "shield_overhead", "delay_overhead",
              "cbf_vs_avoidance_step", "scaling_256_vs_4", "swarm_1024_vs_64",
              "goals_1024_vs_64", "user_subclass_vs_builtin_single",
              "user_python_vs_builtin_single", "user_subclass_vs_builtin_1024",
              "user_python_vs_builtin_1024", "ppo_fps_vs_pendulum", "ppo_native_fps_vs_pendulum",
              "ppo_free_env_fps_vs_pendulum", "ppo_env_share")


def bench_scenario() -> Scenario:
    """One vehicle holding a set-point 0.6 m from an obstacle (always in range), with a 0.5 s
    sensing delay and 0.05 m disc noise."""
    from unicycle_env.params import PRESETS
    from unicycle_env.scenarios import AgentSpec, Obstacle, Scenario
    from unicycle_env.sensing import SensingModel
    from unicycle_env.trajectories import Circle

    p = PRESETS["irobot-create"]
    agent = AgentSpec(params=p, reference=Circle(0.3, 0.05), initial_state=(0.3, 0.0, 1.57, 0, 0),
                      G=0.7, R=0.75, sensing=SensingModel(delay=0.5, noise_radius=0.05),
                      shield=True)
    return Scenario("bench", (agent,), (Obstacle((0.0, 0.75)),), duration=1e6, arena=3.0)


def _rounds(fns: dict[str, Callable[[], float]], repeats: int) -> dict[str, dict]:
    """Alternate the timed functions ``repeats`` times after one warm-up each."""
    for fn in fns.values():
        fn()
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            samples[k].append(fn())
    return {k: {"median": statistics.median(v), "min": min(v), "max": max(v), "samples": v}
            for k, v in samples.items()}


def _timed(step: Callable[[int], None], n: int) -> Callable[[], float]:
    def run() -> float:
        t0 = time.perf_counter()
        for i in range(n):
            step(i)
        return (time.perf_counter() - t0) / n
    return run


# --- 1. single env ---------------------------------------------------------------------------
def _single(n: int, repeats: int, log: Callable[[str], object]) -> dict:
    import gymnasium as gym

    import unicycle_env  # noqa: F401

    ours = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=True)
    pend = gym.make("Pendulum-v1")
    ours.reset(seed=0)
    pend.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (n, 2)).astype(np.float32)
    pacts = np.random.default_rng(0).uniform(-2, 2, (n, 1)).astype(np.float32)

    def step_ours(i):
        _, _, term, trunc, _ = ours.step(acts[i])
        if term or trunc:
            ours.reset()

    def step_pend(i):
        _, _, term, trunc, _ = pend.step(pacts[i])
        if term or trunc:
            pend.reset()

    res = _rounds({"ours": _timed(step_ours, n), "pendulum": _timed(step_pend, n)}, repeats)
    log(f"1. single step: ours {res['ours']['median'] * 1e6:.1f} us, Pendulum-v1 "
        f"{res['pendulum']['median'] * 1e6:.1f} us")
    return {"unit": "s/step", **res,
            "ratio": res["ours"]["median"] / res["pendulum"]["median"]}


# --- 2. multi env ----------------------------------------------------------------------------
def _multi(n: int, repeats: int, log: Callable[[str], object]) -> dict:
    from unicycle_env import multi_v0

    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True)
    par.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (n, 3, 2)).astype(np.float32)
    names = list(par.possible_agents)

    def step_ours(i):
        if not par.agents:
            par.reset()
        par.step({a: acts[i, j] for j, a in enumerate(names)})

    fns = {"ours": _timed(step_ours, n)}
    spread = _mpe2_spread()
    if spread is None:
        log("2. multi env: MPE2 not installed (pip install -c constraints.txt -e '.[bench]'); "
            "peer skipped")
    else:
        peer = spread.parallel_env(N=3, continuous_actions=True, max_cycles=10**9)
        peer.reset(seed=0)
        pnames = list(peer.possible_agents)
        pacts = rng.uniform(0, 1, (n, 3, 5)).astype(np.float32)

        def step_peer(i):
            if not peer.agents:
                peer.reset()
            peer.step({a: pacts[i, j] for j, a in enumerate(pnames)})

        fns["mpe2"] = _timed(step_peer, n)
    res = _rounds(fns, repeats)
    out = {"unit": "s/step", "agents": 3, **res,
           "ours_agent_steps_per_s": 3 / res["ours"]["median"]}
    if "mpe2" in res:
        out["mpe2_agent_steps_per_s"] = 3 / res["mpe2"]["median"]
        out["ratio"] = out["ours_agent_steps_per_s"] / out["mpe2_agent_steps_per_s"]
        log(f"2. multi N=3: ours {out['ours_agent_steps_per_s']:.0f} agent-steps/s, MPE2 "
            f"{out['mpe2_agent_steps_per_s']:.0f}")
    else:
        log(f"2. multi N=3: ours {out['ours_agent_steps_per_s']:.0f} agent-steps/s")
    return out


def _mpe2_spread():
    """MPE2's simple_spread module (``simple_spread_v3``; ``simple_spread_v4`` from mpe2 1.2),
    None when mpe2 is not installed; an installed mpe2 that offers neither raises
    ``RuntimeError`` (a peer that fails to load is an error, not a skip)."""
    import importlib
    import importlib.util

    if importlib.util.find_spec("mpe2") is None:
        return None
    for name in ("simple_spread_v4", "simple_spread_v3"):
        try:
            return importlib.import_module(f"mpe2.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"mpe2.{name}":
                raise
    raise RuntimeError(f"mpe2 {md.version('mpe2')} is installed but offers neither "
                       "simple_spread_v4 nor simple_spread_v3: the multi-env peer cannot load")


# --- 3-5. batched engine ---------------------------------------------------------------------
def _world_stepper(B: int, n_agents: int = 4, shield: bool = True, steps: int = 100,
                   safety_filter: str = "avoidance", conflict: dict | None = None,
                   **options: Any) -> Callable[[], float]:
    """A timed step (and its observations) of B ``crossing`` worlds under random actions, or,
    with ``conflict`` (a dict that receives the share of vehicles whose filter acted), under
    law (10) for every vehicle after it has driven them into the centre, where every filter
    acts (the crossing deadlocks, Remark 4.4, so the conflict lasts through the timing)."""
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.world import World

    radius = max(1.5, 0.95 / np.sin(np.pi / n_agents)) if n_agents > 2 else 1.5
    scenario = make_scenario("crossing", n_agents=n_agents, radius=float(radius), jitter=0.0,
                             **options)
    from unicycle_env.world.observations import ObservationLayout

    w = World(scenario, B, shield=safety_filter, shielded_agents=np.full(n_agents, shield))
    layout = ObservationLayout(w)
    rng = np.random.default_rng(0)
    w.reset(rng)
    acts = rng.uniform(-1, 1, (8, B, n_agents, 2))
    switches = w.switches(background=None if conflict is None else np.ones(n_agents, bool))
    if conflict is not None:
        for _ in range(2000):  # into the conflict: most vehicles' filters acting
            out = w.step(acts[0], rng, switches=switches)
            if out["shield_active"].mean() >= 0.9:
                break
        conflict.setdefault("active", [])

    def step(i):  # a step and its observations, as a peer's step returns them
        out = w.step(acts[i % 8], rng, switches=switches, layout=layout)
        if conflict is not None:
            conflict["active"].append(float(out["shield_active"].mean()))

    return _timed(step, steps)


def _vmas_stepper(B: int, steps: int) -> Callable[[], float]:
    import torch
    import vmas
    from vmas.simulator.dynamics.diff_drive import DiffDrive

    nav = __import__("vmas.scenarios.navigation", fromlist=["Scenario"])

    class DiffDriveNavigation(nav.Scenario):  # type: ignore[name-defined]  # (vmas, untyped)
        def make_world(self, batch_dim, device, **kwargs):
            world = super().make_world(batch_dim, device, **kwargs)
            for agent in world.agents:
                agent.dynamics = DiffDrive(world, integration="rk4")
                agent.dynamics.agent = agent
            return world

    env = vmas.make_env(DiffDriveNavigation(), num_envs=B, device="cpu",
                        continuous_actions=True, n_agents=4, seed=0)
    env.reset()
    acts = [[torch.rand(B, 2) * 2 - 1 for _ in range(4)] for _ in range(8)]
    return _timed(lambda i: env.step(acts[i % 8]), steps)


def _batched(sizes: Sequence[int], steps: int, repeats: int, log: Callable[[str], object]) -> dict:
    out = {}
    try:
        import vmas  # noqa: F401
        have_vmas = True
    except ImportError:
        log("3. batched: VMAS not installed (pip install -c constraints.txt -e '.[bench]'); "
            "peer skipped")
        have_vmas = False
    for B in sizes:
        n = max(2, steps // max(1, B // 64))
        fns = {"ours": _world_stepper(B, steps=n)}
        if have_vmas:
            fns["vmas"] = _vmas_stepper(B, n)
        res = _rounds(fns, repeats)
        entry = {"unit": "s/step", "B": B, "agents": 4, **res,
                 "ours_agent_steps_per_s": 4 * B / res["ours"]["median"]}
        if "vmas" in res:
            entry["vmas_agent_steps_per_s"] = 4 * B / res["vmas"]["median"]
            entry["ratio"] = entry["ours_agent_steps_per_s"] / entry["vmas_agent_steps_per_s"]
            log(f"3. batched B={B}: ours {entry['ours_agent_steps_per_s']:.0f} agent-steps/s, "
                f"VMAS {entry['vmas_agent_steps_per_s']:.0f}")
        else:
            log(f"3. batched B={B}: ours {entry['ours_agent_steps_per_s']:.0f} agent-steps/s")
        out[str(B)] = entry
    return out


def _overheads(B: int, steps: int, repeats: int, log: Callable[[str], object]) -> dict:
    acted_a: dict[str, Any] = {}
    acted_c: dict[str, Any] = {}
    res = _rounds({"shield_on": _world_stepper(B, shield=True, steps=steps),
                   "shield_off": _world_stepper(B, shield=False, steps=steps),
                   "delay_on": _world_stepper(B, shield=True, steps=steps, delay=0.5),
                   "delay_off": _world_stepper(B, shield=True, steps=steps, delay=0.0),
                   "conflict_avoidance": _world_stepper(B, steps=steps, conflict=acted_a),
                   "conflict_cbf": _world_stepper(B, steps=steps, safety_filter="cbf-qp",
                                                  conflict=acted_c)},
                  repeats)
    out = {"B": B, **res,
           "shield_overhead": res["shield_on"]["median"] / res["shield_off"]["median"],
           "delay_overhead": res["delay_on"]["median"] / res["delay_off"]["median"],
           "cbf_vs_avoidance_step": (res["conflict_cbf"]["median"]
                                     / res["conflict_avoidance"]["median"]),
           "conflict_active_share": {"avoidance": float(np.mean(acted_a["active"])),
                                     "cbf-qp": float(np.mean(acted_c["active"]))}}
    log(f"4. overheads B={B}: shield x{out['shield_overhead']:.2f}, delay "
        f"x{out['delay_overhead']:.2f}, cbf-qp / avoidance x{out['cbf_vs_avoidance_step']:.2f} "
        f"(in conflict: filters acting for {100 * out['conflict_active_share']['cbf-qp']:.0f} % "
        f"/ {100 * out['conflict_active_share']['avoidance']:.0f} % of the vehicle-steps)")
    return out


def _scaling(sizes: Sequence[int], steps: int, repeats: int, log: Callable[[str], object]) -> dict:
    res = _rounds({str(N): _world_stepper(1, n_agents=N, steps=steps) for N in sizes}, repeats)
    out = {N: {**r, "per_agent_step": r["median"] / int(N)} for N, r in res.items()}
    log("5. scaling: " + ", ".join(f"N={N}: {v['per_agent_step'] * 1e6:.1f} us/agent-step"
                                   for N, v in out.items()))
    return out


def _goals_stepper(n_agents: int, steps: int) -> Callable[[], float]:
    """A timed step (and its observations) of one ``goals`` world of N vehicles at GCBF+'s
    density, every vehicle on law (10) towards its goal with the paper's law as its shield."""
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.world import World
    from unicycle_env.world.observations import ObservationLayout

    w = World(make_scenario("goals", n_agents=n_agents), 1)
    layout = ObservationLayout(w)
    rng = np.random.default_rng(0)
    w.reset(rng)
    switches = w.switches(background=np.ones(n_agents, bool))
    zeros = np.zeros((1, n_agents, 2))

    def step(i):
        w.step(zeros, rng, switches=switches, layout=layout)

    return _timed(step, steps)


def _swarm(sizes: Sequence[int], steps: int, repeats: int, log: Callable[[str], object]) -> dict:
    """Item 5b: one world of N in ``sizes`` vehicles, under random actions (``crossing`` on one
    circle, as item 5) and in ``goals``; the cost per agent-step, agent-steps/s and the
    world's memory (:attr:`World.nbytes <unicycle_env.world.World.nbytes>`, its arrays)."""
    from unicycle_env.scenarios import make_scenario
    from unicycle_env.world import World, world_bytes

    fns: dict[str, Callable[[], float]] = {}
    for N in sizes:
        fns[f"random_{N}"] = _world_stepper(1, n_agents=N, steps=max(2, steps * 64 // N))
        fns[f"goals_{N}"] = _goals_stepper(N, max(2, steps * 64 // N))
    res = _rounds(fns, repeats)
    out: dict[str, Any] = {}
    for key, r in res.items():
        N = int(key.rsplit("_", 1)[1])
        out[key] = {**r, "per_agent_step": r["median"] / N, "agent_steps_per_s": N / r["median"]}
    for N in sizes:
        w = World(make_scenario("goals", n_agents=N), 1)
        w.reset(np.random.default_rng(0))
        out[f"memory_{N}"] = {"nbytes": w.nbytes, "estimate": world_bytes(
            1, w.N, w.E, w.H, w.slots), "entities": w.E, "slots": w.slots}
    log("5b. swarms: " + ", ".join(
        f"{kind} N={N}: {out[f'{kind}_{N}']['per_agent_step'] * 1e6:.2f} us/agent-step"
        for kind in ("random", "goals") for N in sizes) + "; memory " + ", ".join(
        f"N={N}: {out[f'memory_{N}']['nbytes'] / 2**20:.1f} MiB" for N in sizes))
    return out


# --- a user's filter ---------------------------------------------------------------------------
def _user_filters():
    """The built-in paper's law, an empty subclass of it and a Python filter returning u°."""
    from unicycle_env.safety.avoidance_filter import AvoidanceFilter
    from unicycle_env.safety.base import SafetyFilter

    class Subclass(AvoidanceFilter):
        """An empty subclass of the paper's law (its compiled stage stands for it)."""

    class PassThrough(SafetyFilter):
        """A Python filter: u = u°."""

        name = "pass-through"

        def filter(self, inputs):
            return inputs.u_nominal

    return {"builtin": AvoidanceFilter(), "subclass": Subclass(), "python": PassThrough()}


def _user_filter(n: int, steps_1024: int, repeats: int, log: Callable[[str], object]) -> dict:
    import gymnasium as gym

    import unicycle_env  # noqa: F401

    filters = _user_filters()
    acts = np.random.default_rng(0).uniform(-1, 1, (n, 2)).astype(np.float32)

    def single(f):
        env = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=f)
        env.reset(seed=0)

        def step(i):
            _, _, term, trunc, _ = env.step(acts[i])
            if term or trunc:
                env.reset()

        return _timed(step, n)

    res_single = _rounds({k: single(f) for k, f in filters.items()}, repeats)
    res_1024 = _rounds({k: _world_stepper(1024, steps=steps_1024, safety_filter=f)
                        for k, f in filters.items()}, repeats)
    out = {"single": res_single, "batched_1024": res_1024}
    for where, res in (("single", res_single), ("1024", res_1024)):
        for k in ("subclass", "python"):
            out[f"{k}_vs_builtin_{where}"] = res[k]["median"] / res["builtin"]["median"]
    log(f"5c. a user's filter / the built-in: single env {out['subclass_vs_builtin_single']:.2f} "
        f"(empty subclass), {out['python_vs_builtin_single']:.2f} (Python, u = u°; "
        f"{res_single['python']['median'] * 1e6:.1f} us vs "
        f"{res_single['builtin']['median'] * 1e6:.1f} us); B = 1024: "
        f"{out['subclass_vs_builtin_1024']:.2f}, {out['python_vs_builtin_1024']:.2f}")
    return out


# --- memory ---------------------------------------------------------------------------------
_MEMORY_SCRIPT = """
import resource, numpy as np
from unicycle_env.scenarios import make_scenario
from unicycle_env.world import World
s = make_scenario("crossing", n_agents=4, delay=1.25, detection_radius=1.5, radius=2.5,
                  jitter=0.0)
w = World(s, 8192)
rng = np.random.default_rng(0)
w.reset(rng)
a = rng.uniform(-1, 1, (8192, 4, 2))
sw = w.switches()
for _ in range(10):
    w.step(a, rng, switches=sw)
with open("/proc/self/statm") as fh:
    rss_pages = int(fh.read().split()[1])
import os
print(w.H, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
      rss_pages * os.sysconf("SC_PAGE_SIZE") // 1024)
"""


def _memory(log: Callable[[str], object]) -> dict:
    """Peak resident memory of a process stepping B = 8192 worlds of 4 vehicles with a 1.25 s
    delay buffer (the issue's memory target: < 300 MB)."""
    import subprocess

    res = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT], capture_output=True,
                         text=True, check=True)
    history, peak_kb, now_kb = (int(x) for x in res.stdout.split())
    # ru_maxrss and /proc/self/statm count pages slightly differently: the peak is at least
    # what is resident now
    out = {"B": 8192, "agents": 4, "delay_s": 1.25, "history_samples": history,
           "rss_mb": now_kb / 1024, "peak_rss_mb": max(peak_kb, now_kb) / 1024}
    log(f"memory: B=8192, N=4, 1.25 s delay buffer: resident {out['rss_mb']:.0f} MB while "
        f"stepping (peak {out['peak_rss_mb']:.0f} MB over the process, its import and any "
        "kernel compilation included)")
    return out


# --- cold start -----------------------------------------------------------------------------
_COLD_SCRIPT = """
import json, time
t0 = time.perf_counter()
import gymnasium as gym
import unicycle_env
from unicycle_env.world import kernels as _accel
from unicycle_env.train.bench import bench_scenario
env = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=True)
env.reset(seed=0)
t1 = time.perf_counter()
env.step(env.action_space.sample())
t2 = time.perf_counter()
print(json.dumps({"ready_s": t1 - t0, "first_step_s": t2 - t1, "compiled": sum(
    sum(d.stats.cache_misses.values()) for d in _accel.ENTRY_KERNELS.values()
    if hasattr(d, "stats"))}))
"""


def _cold_start(log: Callable[[str], object]) -> dict:
    """A fresh process's first step of the single env (item 1's configuration), twice: the
    first process may compile the kernels (a new checkout or an edited source), the second must
    load them from numba's on-disk cache; ``ready_s`` is the import, ``gym.make`` and reset
    before it [s], ``compiled`` the kernel signatures the process compiled."""
    import json
    import subprocess

    runs = [json.loads(subprocess.run([sys.executable, "-c", _COLD_SCRIPT], capture_output=True,
                                      text=True, check=True).stdout.strip().splitlines()[-1])
            for _ in range(2)]
    out = {"first": runs[0], "second": runs[1], "first_step_s": runs[1]["first_step_s"]}
    log(f"cold start: a fresh process's first step {runs[1]['first_step_s']:.3f} s after "
        f"{runs[1]['ready_s']:.2f} s of import, make and reset, {runs[1]['compiled']} kernels "
        f"compiled (the process before: {runs[0]['first_step_s']:.2f} s, "
        f"{runs[0]['compiled']} compiled)")
    return out


# --- 6. PPO ----------------------------------------------------------------------------------
def _ppo(total: int, repeats: int, log: Callable[[str], object]) -> dict:
    try:
        import gymnasium as gym
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError:
        log("6. PPO: stable-baselines3 not installed (pip install -c constraints.txt -e "
            "'.[learn]'); skipped")
        return {}
    import unicycle_env  # noqa: F401

    def learn(venv: Any) -> float:
        model = PPO("MlpPolicy", venv, n_steps=256, seed=0, device="cpu", verbose=0)
        t0 = time.perf_counter()
        model.learn(total_timesteps=total)
        return model.num_timesteps / (time.perf_counter() - t0)

    def dummy(env_id, **kw):
        return lambda: learn(make_vec_env(lambda: gym.make(env_id, **kw), n_envs=8, seed=0))

    def native():  # our SB3 VecEnv over one batched world of 8 (what unicycle train uses)
        from unicycle_env.envs.vector import TrackingVectorEnv

        from .sb3 import SB3VecEnv

        venv = SB3VecEnv(TrackingVectorEnv(8, "circle", max_episode_steps=9000))
        venv.seed(0)
        return learn(venv)

    probe = gym.make("unicycle_env/Tracking-v0", scenario="circle")
    spaces = (probe.observation_space, probe.action_space)
    probe.close()
    assert isinstance(spaces[0], gym.spaces.Box)  # (Tracking-v0's observation: a Box)
    zero_obs = np.zeros(spaces[0].shape, spaces[0].dtype)

    class FreeEnv(gym.Env):
        """Tracking-v0's spaces, a step that costs nothing: zeros, reward 0, episodes of
        200 steps (Pendulum's)."""

        def __init__(self) -> None:
            self.observation_space, self.action_space = spaces
            self._k = 0

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self._k = 0
            return zero_obs.copy(), {}

        def step(self, action):
            self._k += 1
            return zero_obs.copy(), 0.0, False, self._k >= 200, {}

    def free():
        return learn(make_vec_env(FreeEnv, n_envs=8, seed=0))

    res = _rounds({"ours": dummy("unicycle_env/Tracking-v0", scenario="circle"),
                   "pendulum": dummy("Pendulum-v1"), "ours_native": native, "free": free},
                  repeats)
    ours, pend, nat, zero = (res[k]["median"]
                             for k in ("ours", "pendulum", "ours_native", "free"))
    log(f"6. PPO fps (DummyVecEnv x 8, n_steps 256): ours {ours:.0f}, Pendulum-v1 {pend:.0f}; "
        f"ours through our batched VecEnv (unicycle train) {nat:.0f}; a free env with our "
        f"spaces {zero:.0f}")
    return {"fps": res, "ratio": ours / pend, "native_ratio": nat / pend,
            "ceiling_ratio": zero / pend, "env_share": 1.0 - ours / zero, "timesteps": total}


def _busy_cores(interval: float = 0.5) -> float | None:
    """How many cores other processes kept busy over ``interval`` seconds while this one
    slept (from ``/proc/stat``; None where it cannot be read)."""
    import os

    def read():
        with open("/proc/stat") as fh:
            vals = [int(x) for x in fh.readline().split()[1:9]]
        return sum(vals), vals[3] + vals[4]  # all, idle + iowait (jiffies)

    try:
        t0, i0 = read()
        time.sleep(interval)
        t1, i1 = read()
    except (OSError, ValueError, IndexError):
        return None
    return (1.0 - (i1 - i0) / max(1, t1 - t0)) * (os.cpu_count() or 1)


def _load_warning(busy: float | None = None) -> str:
    """A warning line when other processes keep more than half a core busy
    (:func:`_busy_cores`), else ''. numba's OpenMP threads spin-wait at every parallel step:
    with a core taken by another process, B = 1024 measured 24 ms per step instead of 1.8 ms."""
    busy = _busy_cores() if busy is None else busy
    if busy is None or busy <= 0.5:
        return ""
    return (f"warning: other processes keep {busy:.1f} cores busy: timings are unreliable, and "
            "the parallel kernels (B >= 64) spin-wait for busy cores; measure on an idle "
            "machine, or set OMP_WAIT_POLICY=passive or NUMBA_NUM_THREADS=1")


def _versions() -> dict:
    out: dict[str, str | None] = {"python": platform.python_version(),
                                  "machine": platform.machine()}
    for pkg in ("numpy", "gymnasium", "pettingzoo", "stable-baselines3", "torch", "mpe2", "vmas"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def markdown(doc: dict) -> str:
    r = doc["ratios"]
    targets = {"single_vs_pendulum": "<= 1.5 (our step time / Pendulum's)",
               "multi_vs_mpe2": ">= 10 (agent-steps/s ratio)",
               "batched_vs_vmas_1": "> 1", "batched_vs_vmas_1024": ">= 5 (moonshot 10)",
               "batched_vs_vmas_8192": ">= 5 (moonshot 10)", "shield_overhead": "<= 1.25",
               "delay_overhead": "(report)",
               "cbf_vs_avoidance_step": "<= 1.5 (cbf-qp step time / the paper's law's, N = 4)",
               "scaling_256_vs_4": "<= 2",
               "swarm_1024_vs_64": "<= 1.5 (per agent-step, one world, random actions)",
               "goals_1024_vs_64": "<= 1.5 (per agent-step, one goals world, law (10) + shield)",
               "user_subclass_vs_builtin_single": "<= 3 (an empty subclass of the paper's law)",
               "user_python_vs_builtin_single": "<= 3 (a Python filter returning u°)",
               "user_subclass_vs_builtin_1024": "<= 1.5 (B = 1024, 4 vehicles)",
               "user_python_vs_builtin_1024": "<= 1.5 (B = 1024, 4 vehicles)",
               "ppo_fps_vs_pendulum": ">= 1.0",
               "ppo_native_fps_vs_pendulum": "(report: our env through its own batched VecEnv)",
               "ppo_free_env_fps_vs_pendulum": "(report: a free env with our spaces, the most "
                                               "ppo_fps_vs_pendulum can reach)",
               "ppo_env_share": "(report: 1 - our fps / the free env's, the share of a PPO "
                                "run our env's step takes)"}
    lines = ["| ratio | measured | target |", "|---|---|---|"]
    for k in RATIO_KEYS:
        v = r.get(k)
        lines.append(f"| {k} | {'skipped' if v is None else f'{v:.3g}'} | {targets[k]} |")
    sw = doc["results"].get("swarm") or {}
    rates = [(int(k.split("_")[1]), v["agent_steps_per_s"]) for k, v in sw.items()
             if k.startswith("random_")]
    if rates:
        lines += ["", "One world, random actions: " + ", ".join(
            f"N = {N}: {v:,.0f} agent-steps/s" for N, v in sorted(rates)) + "; its memory "
            "(goals): " + ", ".join(f"N = {k.split('_')[1]}: {v['nbytes'] / 2**20:.1f} MiB"
                                   for k, v in sw.items() if k.startswith("memory_")) + "."]
    mem = doc["results"].get("memory")
    if mem:
        lines += ["", f"Memory: B = 8192 worlds of 4 vehicles with a 1.25 s delay buffer: "
                  f"{mem['rss_mb']:.0f} MB resident while stepping, peak "
                  f"{mem['peak_rss_mb']:.0f} MB over the process (target < 300 MB resident)."]
    cold = doc["results"].get("cold_start")
    if cold:
        c = cold["second"]
        lines += ["", f"Cold start: a fresh process's first single-env step took "
                  f"{c['first_step_s']:.3f} s (target <= 0.5 s) after {c['ready_s']:.2f} s of "
                  f"import, make and reset; it compiled {c['compiled']} kernels (the process "
                  f"before it: {cold['first']['first_step_s']:.2f} s, "
                  f"{cold['first']['compiled']} compiled)."]
    lines += ["", "Ours includes noisy delayed sensing, the avoidance shield and RK4 with 4 "
              "substeps at 50 Hz; peers run their own default physics (VMAS: DiffDrive rk4)."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None, prog: str = "unicycle bench") -> int:
    """Entry point of ``unicycle bench`` / ``python -m unicycle_env.train.bench``."""
    parser = make_parser(prog, __doc__)
    parser.add_argument("--out", default="results/bench", help="output folder")
    parser.add_argument("--quick", action="store_true",
                        help="fewer steps and repeats, B up to 1024, N up to 64, short PPO")
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds per pair [-]")
    parser.add_argument("--skip-ppo", action="store_true", help="skip item 6")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="multiplies every step count (a smoke run uses 0.05) [-]")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the outputs of an earlier run in --out first (without "
                             "it --out must hold none, or those of the same options)")
    args = parser.parse_args(argv)

    def run() -> int:
        quick = args.quick
        check_count("--repeats", args.repeats)
        repeats = (3 if quick else 5) if args.repeats is None else args.repeats
        if not (math.isfinite(args.scale) and 0 < args.scale <= 100):
            raise ValueError(f"--scale must be a number in (0, 100], got {args.scale}")
        options = {"quick": quick, "repeats": repeats, "skip_ppo": args.skip_ppo,
                   "scale": args.scale}
        out = claim_out(args.out, command="bench", args=options, files=OUTPUTS,
                        overwrite=args.overwrite)

        def s(k: int) -> int:
            return max(2, int(k * args.scale))

        n = s(300 if quick else 2000)
        load = _load_warning()
        if load:
            write(load)
        sizes = [4, 16, 64] if quick else [4, 16, 64, 256]
        swarm = [64, 1024] if quick else [64, 1024, 4096]
        items = [  # (key, what it measures, the measurement given a log)
            ("single", "single env step against Pendulum-v1",
             lambda log: _single(n, 3 * repeats, log)),  # (short rounds: three times as many)
            ("multi", "multi env, N = 3, against MPE2",
             lambda log: _multi(n // 2, 3 * repeats, log)),
            ("batched", "batched engine against VMAS",
             lambda log: _batched([1, 1024] if quick else [1, 1024, 8192],
                                  s(200 if quick else 400), repeats, log)),
            ("overheads", "shield, delay and CBF-QP overheads",
             lambda log: _overheads(256 if quick else 1024, s(20 if quick else 50), repeats,
                                    log)),
            ("scaling", f"one world, N in {sizes}",
             lambda log: _scaling(sizes, s(50 if quick else 200), repeats, log)),
            ("swarm", f"one world of N in {swarm} vehicles (random actions, goals)",
             lambda log: _swarm(swarm, s(20 if quick else 100), repeats, log)),
            ("user_filter", "a user's safety filter against the built-in one",
             lambda log: _user_filter(n, s(20 if quick else 50), repeats, log)),
            ("memory", "memory of B = 8192 worlds (a fresh process)", _memory),
            ("cold_start", "cold start (two fresh processes)", _cold_start),
            ("ppo", "SB3 PPO fps against Pendulum-v1",
             lambda log: ({} if args.skip_ppo
                          else _ppo(2048 if quick else 20000, 1 if quick else 3, log))),
        ]
        results: dict[str, Any] = {}
        began = time.perf_counter()
        for k, (key, what, measure) in enumerate(items, 1):
            tag = f"bench [{k}/{len(items)}]"
            if key == "ppo" and args.skip_ppo:
                write(f"{tag} {what}: skipped (--skip-ppo)")
                results[key] = {}
                continue
            write(f"{tag} {what}: started ({duration(time.perf_counter() - began)} elapsed)")
            t0 = time.perf_counter()

            def log(text, tag=tag, t0=t0):
                write(f"{tag} {text} [{time.perf_counter() - t0:.1f} s]")

            results[key] = measure(log)
        b = results["batched"]
        sc = results["scaling"]
        ratios = {
            "single_vs_pendulum": results["single"]["ratio"],
            "multi_vs_mpe2": results["multi"].get("ratio"),
            **{f"batched_vs_vmas_{B}": b.get(str(B), {}).get("ratio") for B in (1, 1024, 8192)},
            "shield_overhead": results["overheads"]["shield_overhead"],
            "delay_overhead": results["overheads"]["delay_overhead"],
            "cbf_vs_avoidance_step": results["overheads"]["cbf_vs_avoidance_step"],
            "scaling_256_vs_4": (sc["256"]["per_agent_step"] / sc["4"]["per_agent_step"]
                                 if "256" in sc else None),
            **{f"{kind}_1024_vs_64": (results["swarm"][f"{name}_1024"]["per_agent_step"]
                                      / results["swarm"][f"{name}_64"]["per_agent_step"])
               for kind, name in (("swarm", "random"), ("goals", "goals"))},
            **{f"user_{k}": results["user_filter"][k] for k in (
                "subclass_vs_builtin_single", "python_vs_builtin_single",
                "subclass_vs_builtin_1024", "python_vs_builtin_1024")},
            "ppo_fps_vs_pendulum": results["ppo"].get("ratio"),
            "ppo_native_fps_vs_pendulum": results["ppo"].get("native_ratio"),
            "ppo_free_env_fps_vs_pendulum": results["ppo"].get("ceiling_ratio"),
            "ppo_env_share": results["ppo"].get("env_share"),
        }
        doc = {**run_record("bench", options), "versions": _versions(), "quick": quick,
               "repeats": repeats, "results": results, "ratios": ratios}
        atomic_write_json(out / "bench.json", doc)
        atomic_write_text(out / "bench.md", markdown(doc))
        print(markdown(doc))
        print(f"results: {out / 'bench.json'}, {out / 'bench.md'}")
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())

"""A native vector env of B = 3 worlds steps each world exactly as a single env would.

Seeding (``unicycle_env.envs.vector``), as Gymnasium's ``SyncVectorEnv``: every world has its
own generator; ``reset(seed=s)`` seeds world b with ``s + b``, a list seeds world b with
``seed[b]``. So world b of a vector env equals ``gym.make(...)`` reset with that seed, step for
step and across autoresets (after an autoreset both continue their own stream), with sensing
noise, dropouts, random resets, shield on and off, both action types. The vector env steps an
ended world once more at the NEXT_STEP autoreset; it restores that world's generator before it
resets it, so the single env needs no extra step.

Compared step by step to 1e-12: observations, rewards, terminations, truncations and every
info field (the vector env reports the single env's flat keys, all masked in; on the autoreset
steps its restarted sub-envs report the single env's reset infos, as ``SyncVectorEnv`` does).
"""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401  (registers the ids)
from unicycle_env.scenarios import make_scenario
from unicycle_env.sensing import SensingModel

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes

B = 3
TOL = dict(rtol=1e-12, atol=1e-12)
SEEDS = [11, 12, 13]


@dataclasses.dataclass(frozen=True)
class WithSensing:
    """A generator whose episodes are ``base``'s with every vehicle's sensing replaced."""

    base: object
    sensing: SensingModel

    def sample(self, rng):
        ep = self.base.sample(rng)
        return dataclasses.replace(ep, agents=tuple(dataclasses.replace(a, sensing=self.sensing)
                                                    for a in ep.agents))

    def bounds(self):
        return self.base.bounds()


def _delay_only(name):
    """A fixed paper scenario with its sensing reduced to the delay: no random draw at all."""
    s = make_scenario(name)
    return dataclasses.replace(s, agents=tuple(
        dataclasses.replace(a, sensing=SensingModel(delay=a.sensing.delay)) for a in s.agents))


ALL_SOURCES = SensingModel(delay=0.2, noise_radius=0.02, noise_std=0.01, quantization=0.005,
                           dropout_prob=0.3, max_dropout_time=0.1)
SCENARIOS = {
    # no random draws: seeds do not matter
    "example2-delay-only": lambda: _delay_only("paper-example2"),
    # random draws: sensing noise (0.1 m disc, 1 s delay), ...
    "paper-example2": lambda: "paper-example2",
    # ... every sensing error source and random resets, four vehicles
    "crossing-all-sources": lambda: WithSensing(make_scenario("crossing", n_agents=4),
                                                ALL_SOURCES),
    # ... random resets and a scripted non-cooperative mover
    "intruder": lambda: "intruder",
}
RANDOM = {"paper-example2", "crossing-all-sources", "intruder"}
# (time limit, steps): two autoresets each; crossing's vehicles meet after ~5 s
LENGTHS = {"crossing-all-sources": (300, 700)}


def _vector(scenario, max_steps, n=B, **kw):
    return gym.make_vec("unicycle_env/Tracking-v0", num_envs=n,
                        vectorization_mode="vector_entry_point", scenario=scenario,
                        max_episode_steps=max_steps, **kw)


def _single(scenario, max_steps, **kw):
    return gym.make("unicycle_env/Tracking-v0", scenario=scenario, max_episode_steps=max_steps,
                    **kw)


def _policy(obs, k, rng, action_type):
    """Random actions: in accelerations a noisy pull towards the reference (so the vehicles
    meet and the shields act); in wheel torques small random torques, and world 1 at full
    torque for a few steps (an over-speed termination while the others run on)."""
    n = len(obs)
    if action_type == "acceleration":
        return np.clip(-2.0 * obs[:, 0:2] + rng.uniform(-0.5, 0.5, (n, 2)), -1.0, 1.0)
    a = rng.uniform(-0.2, 0.2, (n, 2))
    if n > 1 and 60 <= k < 64:
        a[1] = 1.0
    return a


# --- the comparison -------------------------------------------------------------------------
def _close(where, got, want):
    """``got`` equals ``want`` to 1e-12 (a cheap check; ``assert_allclose`` tells on failure)."""
    g, w = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    with np.errstate(invalid="ignore"):  # inf - inf (nothing sensed: nearest_estimate inf)
        near = np.abs(g - w) <= 1e-12 + 1e-12 * np.abs(w)
    if g.shape != w.shape or not np.all((g == w) | near):
        np.testing.assert_allclose(g, w, **TOL, err_msg=where)


def _same_infos(where, info_v, info_s, b):
    """Sub-env ``b`` of the vector infos ``info_v`` equals the single env's flat ``info_s``:
    the same keys, each masked in, the same values (``(2,)`` rows for the 2-vectors)."""
    assert {k for k in info_v if not k.startswith("_")} - {"final_obs", "final_info"} == set(
        info_s), f"{where}: info keys"
    for key, want in info_s.items():
        assert info_v[f"_{key}"][b], f"{where}: mask _{key}"
        _close(f"{where}: {key}", info_v[key][b], want)


def _same_step(where, vec, single, b, restarted):
    """Compare sub-env ``b`` of a vector step with a single env's step (or, where the vector
    env autoreset ``b``, with the single env's reset, whose infos the vector env reports)."""
    obs_v, rew_v, term_v, trunc_v, info_v = vec
    obs_s, rew_s, term_s, trunc_s, info_s = single
    _close(f"{where}: observation", obs_v[b], obs_s)
    _close(f"{where}: reward", rew_v[b], rew_s)
    assert bool(term_v[b]) == term_s, f"{where}: terminated"
    assert bool(trunc_v[b]) == trunc_s, f"{where}: truncated"
    if restarted:
        assert info_v["time"][b] == 0.0, f"{where}: time on the autoreset step"
    _same_infos(where, info_v, info_s, b)


def _run(case, shield, action_type, *, n_worlds=B, seeds=SEEDS, max_steps=None, steps=None,
         vector_seed=None):
    """Roll a vector env and ``n_worlds`` single envs side by side; returns counts of what
    happened (autoresets, terminations, shield actions)."""
    limit, length = LENGTHS.get(case, (200, 520))
    max_steps = limit if max_steps is None else max_steps
    steps = length if steps is None else steps
    scenario = SCENARIOS[case]()
    kw = dict(shield=shield, action_type=action_type)
    vec = _vector(scenario, max_steps, n=n_worlds, **kw)
    singles = [_single(scenario, max_steps, **kw) for _ in range(n_worlds)]
    obs_v, info_v = vec.reset(seed=vector_seed if vector_seed is not None
                              else (seeds if n_worlds > 1 else seeds[0]))
    resets = [env.reset(seed=s) for env, s in zip(singles, seeds, strict=False)]
    for b, (obs_s, info_s) in enumerate(resets):
        np.testing.assert_allclose(obs_v[b], obs_s, **TOL, err_msg=f"reset, env {b}")
        _same_infos(f"{case}, shield={shield}, {action_type}: reset, env {b}", info_v, info_s, b)
    rng = np.random.default_rng(7)
    ended = np.zeros(n_worlds, bool)
    seen = {"autoresets": 0, "terminations": 0, "truncations": 0, "shield": 0}
    obs = obs_v
    for k in range(steps):
        actions = _policy(obs, k, rng, action_type)
        out_v = vec.step(actions)
        for b, env in enumerate(singles):
            where = f"{case}, shield={shield}, {action_type}: step {k}, env {b}"
            if ended[b]:
                obs_r, info_r = env.reset()
                out_s = (obs_r, 0.0, False, False, info_r)
                seen["autoresets"] += 1
            else:
                out_s = env.step(actions[b])
            _same_step(where, out_v, out_s, b, restarted=bool(ended[b]))
            ended[b] = out_s[2] or out_s[3]
            seen["terminations"] += bool(out_s[2])
            seen["truncations"] += bool(out_s[3])
        seen["shield"] += int(np.sum(out_v[4]["shield_active"]))
        obs = out_v[0]
    return seen


@pytest.mark.parametrize("action_type", ["acceleration", "wheel_torque"])
@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("case", list(SCENARIOS))
def test_each_world_equals_a_single_env(case, shield, action_type):
    """World b of a B = 3 vector env reset with per-env seeds equals a single env reset with
    seed b, step for step and across autoresets (time limits and terminations)."""
    seen = _run(case, shield, action_type)
    assert seen["autoresets"] >= B and seen["truncations"] >= B  # the time limit, twice
    if action_type == "wheel_torque" and not shield:
        assert seen["terminations"] >= 1  # world 1's over-speed: autoresets out of step
    if shield and action_type == "acceleration" and case != "intruder":
        assert seen["shield"] > 0  # the shield acted


@pytest.mark.parametrize("shield", [False, True])
def test_an_int_seed_seeds_world_b_with_seed_plus_b(shield):
    """``reset(seed=s)`` is ``SyncVectorEnv``'s convention: world b is a single env seeded s + b."""
    seen = _run("crossing-all-sources", shield, "acceleration", seeds=[20, 21, 22],
                vector_seed=20, steps=400)
    assert seen["autoresets"] >= B


def test_the_seeds_matter_where_draws_are_random():
    """The comparison can fail: world b is not a single env seeded otherwise (noise and random
    resets), nor is it world b of a vector env seeded otherwise."""
    with pytest.raises(AssertionError):
        _run("crossing-all-sources", True, "acceleration", seeds=[11, 12, 13],
             vector_seed=[11, 13, 12], steps=60)
    with pytest.raises(AssertionError):
        _run("crossing-all-sources", True, "acceleration", seeds=[11, 12, 13],
             vector_seed=12, steps=60)

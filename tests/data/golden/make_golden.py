"""Regenerate the golden trajectories of ``tests/unicycle_env/test_golden.py``.

    .venv/bin/python tests/data/golden/make_golden.py            # all cases
    .venv/bin/python tests/data/golden/make_golden.py intruder   # some cases
    .venv/bin/python tests/data/golden/make_golden.py --check-sensitivity   # and measure how
        # much a 1e-13 m perturbation grows (refuses a case beyond 1e3x)

Each case rolls a :class:`unicycle_env.world.World` forward with the analytic tracking law for
every vehicle (``background`` all True), the scenario's default shields and the random stream
``numpy.random.default_rng(0)`` (reset and sensing), and stores ``<case>.npz`` here: every
``every``-th step the full state and the sensing estimates, the step's measurements, inputs,
torques and rewards; the shield flags of every step, their counts and the closest distance of
the whole rollout. The test replays the same :func:`rollout` on both backends and compares to
1e-9. Each horizon includes avoidance and keeps the rollout insensitive to rounding (a 1e-13 m
perturbation grows less than 1e3x, ``--check-sensitivity``), so a refactor that only reorders
arithmetic passes.

REGENERATE ONLY FOR AN INTENTIONAL PHYSICS CHANGE (dynamics, integrator, tracking law, shield,
sensing, the order of the random draws, a scenario's data), never to make a failing test pass
after a refactor that should not change the trajectories, and say in the commit message why
the trajectories changed. Generate with the default (compiled) backend and then run the test,
which checks the numpy backend against the same files.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from unicycle_env.scenarios import PAPER_SCENARIOS, make_scenario
from unicycle_env.sensing import SensingModel
from unicycle_env.world import World

HERE = Path(__file__).resolve().parent
SEED = 0
FORMAT = 1


@dataclasses.dataclass(frozen=True)
class WithSensing:
    """A generator whose episodes are ``base``'s with every vehicle's sensing replaced."""

    base: object
    sensing: SensingModel

    def sample(self, rng: np.random.Generator):
        ep = self.base.sample(rng)
        return dataclasses.replace(ep, agents=tuple(dataclasses.replace(a, sensing=self.sensing)
                                                    for a in ep.agents))

    def bounds(self) -> dict[str, float]:
        return self.base.bounds()


# Every error source of the sensing model: delay, disc and Gaussian noise, quantisation and
# dropouts with a bounded hold.
NOISY = SensingModel(delay=0.2, noise_radius=0.02, noise_std=0.01, noise_clip=3.0,
                     quantization=0.005, dropout_prob=0.3, max_dropout_time=0.1)

CASES: dict[str, dict] = {
    # name: scenario factory, worlds B, control steps (50 Hz), sampling period (steps), and
    # for B > 1 the step after which world 1 alone is reset (a partial reset mid-stream).
    # The lengths reach well into the avoidance manoeuvres (first shield action: example1
    # step ~1916, experiments 1-2 ~1820, example2 ~56, experiment3 ~486).
    # Regenerated (issue 14) for two intentional changes: the sensing gate is the delayed
    # centre z_e^c(t − T_i) within R_i, not the present true distance (every case with a
    # delay: all but paper-example1, which has none and is unchanged), and Experiment 3
    # starts with headings along the square's edge instead of its diagonal.
    "paper-example1": dict(scenario=lambda: make_scenario("paper-example1"), n_worlds=1,
                           steps=2500, every=25),
    "paper-example2": dict(scenario=lambda: make_scenario("paper-example2"), n_worlds=1,
                           steps=1000, every=10),
    "paper-experiment1": dict(scenario=lambda: make_scenario("paper-experiment1"), n_worlds=1,
                              steps=2500, every=25),
    "paper-experiment2": dict(scenario=lambda: make_scenario("paper-experiment2"), n_worlds=1,
                              steps=2500, every=25),
    "paper-experiment3": dict(scenario=lambda: make_scenario("paper-experiment3"), n_worlds=1,
                              steps=1000, every=10),
    # Crossing: the four vehicles jam in the middle from step ~250 on, where the avoidance
    # law's output flips under perturbations of 1e-13 m (measured: the state moves by 0.4 m at
    # step 271), so the golden stops at step 265, after 15-20 shielded steps per vehicle
    # (``--check-sensitivity`` measures it).
    "crossing-noisy": dict(scenario=lambda: WithSensing(make_scenario("crossing", n_agents=4),
                                                        NOISY),
                           n_worlds=2, steps=265, every=5),
    # A faster mover than the default, so both worlds meet it within the horizon.
    "intruder": dict(scenario=lambda: make_scenario("intruder", intruder_speed=0.2), n_worlds=2,
                     steps=3000, every=25, reset_world1_after=1500),
}
assert set(PAPER_SCENARIOS) <= set(CASES)

# Per sampled step (stored every ``every`` steps, the last step included): the world's state
# and estimates, the step's outputs (physics, not diagnostics: no per-filter values), rewards.
WORLD = ("state", "est", "sensed", "t")
OUTPUTS = ("min_distance", "margin", "tracking_error", "cost", "contact", "torques",
           "requested_torques", "u_nominal", "u", "shield_active", "saturated",
           "nearest_estimate")
REWARDS = ("reward_tracking", "reward_effort", "reward_safety", "reward_contact")
SAMPLED = WORLD + OUTPUTS + REWARDS
# Per step, every step (and ``closest``: the smallest ``min_distance`` over all steps).
EVERY_STEP = ("all_shield_active",)


def rollout(case: str, perturb: float = 0.0) -> dict[str, np.ndarray]:
    """The trajectory of ``case`` computed by the current code (the active backend).

    ``perturb`` [m] is added to every vehicle's x after each reset (for the sensitivity check
    only; 0 for the goldens).
    """
    c = CASES[case]
    w = World(c["scenario"](), c["n_worlds"])
    rng = np.random.default_rng(SEED)
    w.reset(rng)
    w.state[..., 0] += perturb
    background = np.ones(w.N, dtype=bool)
    action = np.zeros((w.B, w.N, 2))  # replaced by law (10) for every vehicle
    rows: dict[str, list] = {k: [] for k in SAMPLED + EVERY_STEP}
    closest = None
    every, steps = c["every"], c["steps"]
    for k in range(1, steps + 1):
        out = w.step(action, rng, background=background)
        if k == c.get("reset_world1_after"):
            w.reset(rng, [1])
            w.state[1, :, 0] += perturb
        rows["all_shield_active"].append(out["shield_active"].copy())
        dist = out["min_distance"]
        closest = dist.copy() if closest is None else np.minimum(closest, dist)
        if k % every == 0 or k == steps:
            rewards = w.rewards(out)
            for key in REWARDS:
                rows[key].append(np.array(rewards[key[len("reward_"):]], copy=True))
            rows["state"].append(w.state.copy())
            # Estimates only where held (an entity out of range has none).
            sensed = w.sensed_entities()  # (B, N, E): the slots spread over the entities
            rows["est"].append(np.where(sensed[..., None], w.estimates_by_entity(), 0.0))
            rows["sensed"].append(sensed)
            rows["t"].append(w.t.copy())
            for key in OUTPUTS:
                rows[key].append(np.array(out[key], copy=True))
    data = {k: np.stack(v) for k, v in rows.items()}
    data["steps_sampled"] = np.array([k for k in range(1, steps + 1)
                                      if k % every == 0 or k == steps])
    data["shield_counts"] = data["all_shield_active"].sum(axis=0)  # (B, N) steps active
    data["closest"] = closest  # (B, N) smallest min_distance over all steps [m]
    return data


def meta(case: str) -> dict:
    c = CASES[case]
    return {"format": FORMAT, "case": case, "seed": SEED, "n_worlds": c["n_worlds"],
            "steps": c["steps"], "every": c["every"],
            "reset_world1_after": c.get("reset_world1_after")}


def path(case: str) -> Path:
    return HERE / f"{case}.npz"


def write(case: str) -> Path:
    data = rollout(case)
    p = path(case)
    np.savez_compressed(p, meta=np.array(json.dumps(meta(case))), **data)
    return p


SENSITIVITY_EPS = 1e-13
SENSITIVITY_LIMIT = 1e3


def sensitivity(case: str) -> float:
    """How much a perturbation of ``SENSITIVITY_EPS`` m of the initial x grows over the golden:
    the largest ``|Δ state| / eps`` over the stored steps. Below ``SENSITIVITY_LIMIT`` a change
    of rounding (reordered arithmetic, ~1e-16 relative) stays far below the test's 1e-9."""
    a, b = rollout(case), rollout(case, perturb=SENSITIVITY_EPS)
    return float(np.abs(a["state"] - b["state"]).max() / SENSITIVITY_EPS)


def main(argv: list[str]) -> None:
    from unicycle_env.world import kernels as _accel

    check = "--check-sensitivity" in argv
    argv = [a for a in argv if a != "--check-sensitivity"]
    cases = argv or list(CASES)
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        raise SystemExit(f"unknown case(s) {unknown}; allowed: {', '.join(CASES)}")
    print(f"backend: {'compiled' if _accel.enabled() else 'numpy'}")
    for case in cases:
        p = write(case)
        with np.load(p) as z:
            counts = z["shield_counts"].tolist()
        print(f"{p.name}: {CASES[case]['steps']} steps, shield active steps per vehicle "
              f"{counts}, {p.stat().st_size / 1024:.1f} KiB")
        if check:
            amp = sensitivity(case)
            print(f"  sensitivity: a {SENSITIVITY_EPS:g} m perturbation grows {amp:.3g}x")
            if amp > SENSITIVITY_LIMIT:
                raise SystemExit(f"{case}: the trajectory is too sensitive for a 1e-9 golden "
                                 f"({amp:.3g}x > {SENSITIVITY_LIMIT:g}x); shorten it")


if __name__ == "__main__":
    main(sys.argv[1:])

"""``uncertified_time``: the share of a vehicle's control periods outside what the design's
certificate covers — several entities sensed at once, an uncertified design, or sensing
without a shield — checked against the world's own sensing, step by step."""

import numpy as np
import pytest

from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.safety.design import certify
from unicycle_env.scenarios import make_scenario
from unicycle_env.train import metrics as mt
from unicycle_env.train.rollout import run_episodes


def _run(name, shield, steps=1500, **options):
    """The metric's values and, per vehicle, the steps sensing one and several entities."""
    seen = {"one": 0, "several": 0, "alive": None}

    def on_step(c, w, running):  # after the reset and each step (running: after it)
        if seen["alive"] is not None:  # the step counts for the episodes alive before it
            count = w.sensed[0].sum(axis=-1)
            seen["one"] = seen["one"] + (count > 0) * seen["alive"]
            seen["several"] = seen["several"] + (count > 1) * seen["alive"]
        seen["alive"] = bool(running[0])

    rows, _ = run_episodes(make_scenario(name, **options), TrackingAgent(), shield=shield,
                           episodes=1, seed=0, batch=1, max_steps=steps, on_step=on_step)
    values = np.array([r["uncertified_time"] for r in rows])
    n = np.array([r["steps"] for r in rows])
    return values, seen["one"] / n, seen["several"] / n


def test_it_is_registered_in_percent_and_not_a_default_column():
    m = mt.get_metric("uncertified_time")
    assert m.percent and not m.table and "pairwise" in m.doc


def test_a_certified_pair_is_covered_and_an_uncertified_design_is_not():
    # Example 1 is certified and meets one obstacle at a time: the whole run is covered.
    values, one, several = _run("paper-example1", "avoidance", steps=3000)
    assert one.max() > 0.05 and several.max() == 0 and values.max() == 0.0
    # Example 2's design fails (21): every period sensing the other vehicle is outside.
    sc = make_scenario("paper-example2")
    from unicycle_env.world import World

    assert not certify(World(sc, 1).designs[0]["moving"]).certified
    values, one, _ = _run("paper-example2", "avoidance", steps=3000)
    assert one.max() > 0.05
    np.testing.assert_allclose(values, one, atol=1e-12)


@pytest.mark.parametrize("shield", ["avoidance", "none"])
def test_several_neighbours_at_once_and_no_shield_are_outside(shield):
    sc = make_scenario("crossing", n_agents=3)
    from unicycle_env.world import World

    assert all(certify(d).certified for ds in World(sc, 1).designs for d in ds.values())
    values, one, several = _run("crossing", shield, n_agents=3)
    assert several.max() > 0.05
    np.testing.assert_allclose(values, several if shield == "avoidance" else one, atol=1e-12)

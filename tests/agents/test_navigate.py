"""The navigation rule (unicycle_env.agents.navigate): its shortest-path trees, its carrot, its
plumbing in ResolvingPolicy and run_episodes, and that it leaves a trap the detour rule loops
in."""

import dataclasses
import itertools
import math

import numpy as np
import pytest

from unicycle_env.agents.navigate import (
    NAVIGATE_DEFAULTS,
    StaticMap,
    plan_fields,
    shortest_path_tree,
)
from unicycle_env.agents.registry import check_policy, make_policy
from unicycle_env.agents.resolve import DETOUR_STATE, ResolvingPolicy
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.scenarios import make_scenario
from unicycle_env.scenarios.base import Obstacle
from unicycle_env.trajectories import SetPoint
from unicycle_env.world import World
from unicycle_env.world.observations import ObservationLayout

PLAN = {k: NAVIGATE_DEFAULTS[k] for k in ("cell", "margin", "plan_clearance", "wall",
                                          "goal_cost", "goal_radius")}


def _walk(tree, start):
    """The cells from ``start`` along ``tree`` until a cell points to itself."""
    ny = tree.shape[1]
    flat, cells = start[0] * ny + start[1], []
    for _ in range(tree.size):
        cells.append(divmod(int(flat), ny))
        nxt = int(tree.flat[flat])
        if nxt == flat:
            return cells
        flat = nxt
    raise AssertionError("the tree has a cycle")


def test_the_tree_on_a_uniform_grid_gives_octile_shortest_paths():
    cost = np.ones((30, 20))
    goal = (4, 15)
    tree = shortest_path_tree(cost, goal)
    for start in ((29, 0), (0, 0), (4, 2), (20, 15), (4, 15)):
        cells = _walk(tree, start)
        assert cells[-1] == goal
        length = sum(math.hypot(a[0] - b[0], a[1] - b[1]) for a, b in itertools.pairwise(cells))
        dx, dy = abs(start[0] - goal[0]), abs(start[1] - goal[1])
        octile = max(dx, dy) + (math.sqrt(2.0) - 1.0) * min(dx, dy)
        assert length == pytest.approx(octile, abs=1e-9)


def test_the_tree_goes_round_a_dear_wall_and_through_it_only_when_closed():
    cost = np.ones((21, 21))
    cost[10, 0:18] = 51.0  # a wall across x = 10 with a gap at y >= 18
    cells = _walk(shortest_path_tree(cost, (20, 5)), (0, 5))
    assert cells[-1] == (20, 5) and all(cost[c] == 1.0 for c in cells)
    assert any(c[1] >= 18 for c in cells)  # through the gap
    cost[10, :] = 51.0  # closed: the tree still leads to the goal, once across the wall
    cells = _walk(shortest_path_tree(cost, (20, 5)), (0, 5))
    assert cells[-1] == (20, 5) and sum(cost[c] > 1.0 for c in cells) == 1


@pytest.mark.parametrize("cost, goal, match", [
    (np.ones((0, 3)), (0, 0), "non-empty"), (np.ones(5), (0, 0), "2-d"),
    (np.full((3, 3), 0.5), (0, 0), ">= 1"), (np.full((3, 3), np.nan), (0, 0), "finite"),
    (np.ones((3, 3)), (3, 0), "outside")])
def test_bad_trees_are_refused(cost, goal, match):
    with pytest.raises(ValueError, match=match):
        shortest_path_tree(cost, goal)


def _world(obstacles, start=(-2.5, 0.0), goal=(2.5, 0.0), n=1, B=1):
    base = make_scenario("goals", n_agents=1).sample(np.random.default_rng(0))
    agents = tuple(dataclasses.replace(base.agents[0],
                                       initial_state=(start[0], start[1] + 0.8 * i, 0.0, 0.0, 0.0),
                                       reference=SetPoint(point=(goal[0], goal[1] + 0.8 * i)))
                   for i in range(n))
    sc = dataclasses.replace(base, agents=agents,
                             obstacles=tuple(Obstacle(c, 0.5) for c in obstacles),
                             duration=90.0, arena=6.0)
    w = World(sc, B, shield="avoidance")
    w.reset(np.random.default_rng(0))
    return sc, w


def test_the_carrot_leads_round_the_discs_to_the_goal():
    wall = [(0.0, y) for y in np.arange(-1.5, 1.51, 0.5)]
    _, w = _world(wall)
    m = StaticMap.of_world(w)
    assert m.planned.all() and m.discs.shape == (1, len(wall), 2)
    f = plan_fields(m, w.front_points(), **PLAN)
    z = w.front_points().reshape(1, 2)
    for _ in range(400):  # the carrot, followed: clear of every disc's plan clearance
        nxt = f.carrot(z, 1, NAVIGATE_DEFAULTS["near"])
        if np.array_equal(nxt, z):
            break
        d = np.min(np.linalg.norm(np.asarray(wall) - nxt, axis=1))
        assert d >= PLAN["plan_clearance"]
        z = nxt
    assert np.linalg.norm(z - (2.5, 0.0)) < 1e-12  # the goal, once within `near` of it
    with pytest.raises(ValueError, match="one row per vehicle"):
        f.carrot(np.zeros((3, 2)), 5, 0.5)


def test_the_navigate_rule_needs_its_map_and_one_row_per_vehicle():
    _, w = _world([(0.0, 0.0)], n=2, B=2)
    obs = ObservationLayout(w).build().reshape(4, -1)
    p = ResolvingPolicy(rule="navigate")
    assert p.state_keys == DETOUR_STATE
    with pytest.raises(ValueError, match="on_reset"):
        p.predict(obs)
    p.on_reset(w)
    p.predict(obs)
    with pytest.raises(ValueError, match="4 vehicles"):
        p.predict(obs[:3])


def test_near_its_goal_with_nothing_sensed_the_rule_is_law_10_bit_for_bit():
    _, w = _world([], start=(2.2, 0.1))
    obs = ObservationLayout(w).build().reshape(1, -1)
    p = ResolvingPolicy(rule="navigate")
    p.on_reset(w)
    got, _ = p.predict(obs)
    want, _ = TrackingAgent().predict(obs, deterministic=True)
    np.testing.assert_array_equal(np.asarray(got).ravel(), np.asarray(want).ravel())


@pytest.mark.parametrize("kwargs, match", [
    ({"navigation": {"cell": 0.0}}, "cell"), ({"navigation": {"look": 0}}, "look"),
    ({"navigation": {"look": 2.5}}, "look"), ({"navigation": {"wall": -1.0}}, "wall"),
    ({"navigation": {"speed": 1.0}}, "unknown"), ({"navigation": [1]}, "dict"),
    ({"navigation": {"cell": 0.2}, "rule": "detour"}, "navigate rule's")])
def test_bad_navigation_parameters_are_named(kwargs, match):
    kwargs = {"rule": "navigate", **kwargs}
    with pytest.raises(ValueError, match=match):
        ResolvingPolicy(**kwargs)


def test_the_registry_names_the_navigation_rule():
    sc = make_scenario("goals", n_agents=2)
    p = make_policy("tracking-navigate", sc)
    assert p.rule == "navigate" and p.parameters["navigation"] == NAVIGATE_DEFAULTS
    inner = make_policy("navigate:zero", sc)
    assert inner.rule == "navigate" and inner.base is not None
    for twice in ("navigate:detour:zero", "navigate:tracking-navigate",
                  "detour:tracking-navigate"):
        with pytest.raises(ValueError, match="twice"):
            check_policy(twice)


def test_navigation_leaves_a_deep_cup_the_detour_loops_in():
    """One vehicle inside a cup of discs (its bottom a 4 m wall between the vehicle and its
    set-point 4 m east, its sides 2.5 m long): the detour rule follows the bottom, spends its
    15 s before the mouth and goes back in, for the whole 90 s; the navigation rule drives out
    of the mouth and round, and arrives, untouched."""
    from unicycle_env.train.metrics import episode_values
    from unicycle_env.train.rollout import run_episodes

    cup = ([(0.0, y) for y in np.arange(-2.0, 2.01, 0.5)]
           + [(x, s * 2.0) for x in (-0.5, -1.0, -1.5, -2.0, -2.5) for s in (-1, 1)])
    sc, _ = _world(cup, start=(-1.5, 0.0))
    got = {}
    for rule in ("detour", "navigate"):
        rows, _ = run_episodes(sc, ResolvingPolicy(rule=rule), shield="avoidance", episodes=2,
                               seed=0, batch=2)
        got[rule] = {m: episode_values(rows, m) for m in ("reached", "safe", "violation")}
    assert not any(got["detour"]["reached"]), "the detour leaves the cup: the test tests nothing"
    assert all(got["navigate"]["reached"]) and all(got["navigate"]["safe"])
    assert not any(got["navigate"]["violation"])


def test_a_new_episode_without_its_map_is_refused_and_dicts_are_matched_by_name():
    _, w = _world([(0.0, 0.0)], n=3)
    obs = ObservationLayout(w).build().reshape(3, -1)
    p = ResolvingPolicy(rule="navigate")
    p.on_reset(w)
    start = np.ones(3, bool)
    first, _ = p.predict(obs, episode_start=start)
    p.predict(obs)
    with pytest.raises(ValueError, match="without on_reset"):
        p.predict(obs, episode_start=start)
    names = ["robot_0", "robot_1", "robot_2"]
    p.on_reset(w)
    with pytest.raises(ValueError, match="by name"):  # no names given with the map
        p.predict({n: obs[i] for i, n in enumerate(names)})
    p.on_reset(w, agents=names)
    shuffled = {n: obs[i] for i, n in reversed(list(enumerate(names)))}
    by_name, _ = p.predict(shuffled, episode_start={n: True for n in names})
    for i, n in enumerate(names):  # each agent's action is its own row's
        np.testing.assert_array_equal(by_name[n], first[i])
    with pytest.raises(ValueError, match="3 vehicles"):
        p.on_reset(w, agents=names[:2])
    p.reset()  # forgets the map
    with pytest.raises(ValueError, match="on_reset"):
        p.predict(obs)


def test_a_vehicle_with_a_moving_reference_keeps_the_detour_rule_bit_for_bit():
    from unicycle_env.train.rollout import run_episodes

    sc = make_scenario("paper-example1")
    rows = {rule: run_episodes(sc, ResolvingPolicy(rule=rule), shield="avoidance", episodes=2,
                               seed=0, batch=2, max_steps=400)[0]
            for rule in ("detour", "navigate")}
    assert repr(rows["detour"]) == repr(rows["navigate"])  # (NaN fields compare as text)


def test_the_carrot_is_the_goal_once_the_walk_reaches_its_cell():
    _, w = _world([], start=(1.9, 0.0))  # the front point 0.48 m from the goal, look 5 cells
    f = plan_fields(StaticMap.of_world(w), w.front_points(), **PLAN)
    np.testing.assert_array_equal(f.carrot(w.front_points().reshape(1, 2), 5, 0.0),
                                  [[2.5, 0.0]])
    with pytest.raises(ValueError, match="larger cell"):
        plan_fields(StaticMap.of_world(w), w.front_points(), **{**PLAN, "cell": 0.002})

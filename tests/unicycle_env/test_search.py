"""The neighbour search: the grid gives what every pair gives, bit for bit.

The search stage finds each vehicle's sensed set (the gate on the delayed centres) and the
true-distance measurements (nearest entity, margin to r, cost, contact) on a uniform grid of
cells, ring by ring (:func:`unicycle_env.world.stages._search`). Here worlds of many vehicles
in dense clusters — obstacles, a mover, three different delays, every sensing error, slots that
must grow — step under random actions with ``search="grid"`` and ``search="all-pairs"``, in
both backends: every state array, column and observation must be equal; and the sets and
measurements must be those of a dense all-pairs computation written here from the world's
definitions (``World``'s module docstring).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
import pytest

from unicycle_env.scenarios import Mover, Obstacle, Scenario, make_scenario
from unicycle_env.sensing import SensingModel
from unicycle_env.trajectories import Lissajous
from unicycle_env.world import World
from unicycle_env.world import kernels as _accel
from unicycle_env.world.consts import GRID_MIN_ENTITIES
from unicycle_env.world.observations import ObservationLayout

BACKENDS = ["numpy"] + (["compiled"] if _accel.available() else [])


def _swarm(n: int = 40, n_obstacles: int = 12) -> Scenario:
    """``crossing`` vehicles with three delays and every error source, obstacles and a mover
    in the middle (the starts on the circle stay clear of them)."""
    tpl = make_scenario("crossing", n_agents=n, radius=16.0).sample(np.random.default_rng(0))
    models = [SensingModel(delay=d, noise_radius=0.02, noise_std=0.01, quantization=0.01,
                           dropout_prob=0.2, max_dropout_time=0.1) for d in (0.0, 0.1, 0.25)]
    agents = tuple(dc.replace(a, sensing=models[i % 3]) for i, a in enumerate(tpl.agents))
    rng = np.random.default_rng(1)
    obstacles = tuple(Obstacle(tuple(rng.uniform(-2.0, 2.0, 2)), float(rng.uniform(0.2, 0.5)))
                      for _ in range(n_obstacles))
    obstacles += (Obstacle((300.0, 40.0), 0.5),)  # far outside the vehicles' box: edge cells
    mover = Mover(Lissajous(center=(0.0, 0.0), amp=(1.5, 1.0), freq=(0.05, 0.07)), 0.4)
    return Scenario("swarm-test", agents, obstacles, movers=(mover,), arena=20.0)


def _cluster(w: World, rng, width: float) -> None:
    """Every vehicle placed at random in a square of ``width`` [m] around the origin, then
    sensed there (the history starts at the placed positions)."""
    w.state[..., :2] = rng.uniform(-width / 2, width / 2, (w.B, w.N, 2))
    w.state[..., 2] = rng.uniform(-np.pi, np.pi, (w.B, w.N))
    w.hist[:] = w.entity_positions()[:, None]
    w.sense(rng)


def _play(backend: str, search: str, steps: int = 60, width: float = 1.5):
    w = World(_swarm(), 2, backend=backend, search=search, shield="avoidance")
    layout = ObservationLayout(w, 3)
    rng = np.random.default_rng(5)
    w.reset(rng)
    _cluster(w, rng, width)
    rows = [(w.neighbours.copy(), w.est.copy(), w.drops.copy())]
    arng = np.random.default_rng(6)
    for k in range(steps):
        out = w.step(arng.uniform(-1, 1, (w.B, w.N, 2)), rng, layout=layout)
        rows.append((out.f, out.b, out.obs, w.state.copy(), w.neighbours.copy(),
                     w.est.copy(), w.drops.copy()))
        if k % 20 == 10:  # and again into a cluster, mid-run
            _cluster(w, rng, width)
    return w, rows


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_grid_equals_all_pairs_bit_for_bit(backend):
    wg, grid = _play(backend, "grid")
    wa, pairs = _play(backend, "all-pairs")
    assert wg.slots == wa.slots > 16  # the clusters made the slots grow
    for k, (a, b) in enumerate(zip(grid, pairs, strict=True)):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"step {k}")
    sensed = np.mean([(r[-3] >= 0).sum(axis=-1).mean() for r in grid[1:]])
    assert sensed > 3  # vehicles sensed several entities at once on average


def test_both_backends_search_alike():
    if len(BACKENDS) < 2:
        pytest.skip("numba is not installed")
    _, a = _play("numpy", "grid", steps=30)
    _, b = _play("compiled", "grid", steps=30)
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v, err_msg=f"step {k}")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("size", [(40, 12), (8, 3)], ids=["grid", "one-cell"])
def test_the_sets_and_measurements_are_the_dense_definitions(backend, size):
    """Against every pair, computed here: entity e (not itself) is sensed iff
    ‖z_i − z_e^c(t − T_i)‖ <= R_i; min_distance and margin are the minima over every other
    entity of ‖z_i − z_e^c‖ and of that minus r_ie; cost: some distance < r_ie; contact: some
    centre distance < (d_i + d_e)/2. In clusters and spread out (where the nearest entity is
    many cells away); a world of more entities than GRID_MIN_ENTITIES and one of fewer (the
    compiled search's one cell)."""
    w = World(_swarm(*size), 2, backend=backend)
    assert (w.E > GRID_MIN_ENTITIES) == (size[0] == 40)
    rng = np.random.default_rng(2)
    w.reset(rng)
    arng = np.random.default_rng(3)
    checked = 0
    for k in range(80):
        if k in (0, 40):
            _cluster(w, rng, 2.5 if k == 0 else 14.0)
        out = w.step(arng.uniform(-1, 1, (w.B, w.N, 2)), rng)
        z = w.front_points()
        gate = np.linalg.norm(z[:, :, None] - w.delayed_centres(), axis=-1)
        want = (gate <= w.R[None, :, None]) & w.not_self()[None]
        np.testing.assert_array_equal(w.sensed_entities(), want, err_msg=f"step {k}")
        ent = np.where(w.neighbours >= 0, w.neighbours, w.E + 1)  # sets first, then empty
        assert np.all((np.diff(ent, axis=-1) > 0) | (ent[..., 1:] == w.E + 1))
        pos = w.entity_positions()
        d = np.linalg.norm(z[:, :, None] - pos[:, None], axis=-1)
        d = np.where(w.not_self()[None], d, np.inf)
        r = w.pair_table(w.gain_r)[None]
        np.testing.assert_array_equal(out["min_distance"], d.min(axis=-1))
        np.testing.assert_array_equal(out["margin"], (d - r).min(axis=-1))
        np.testing.assert_array_equal(out["cost"], (d < r).any(axis=-1))
        c = np.linalg.norm(w.state[:, :, None, :2] - pos[:, None], axis=-1)
        touch = c < 0.5 * (np.asarray(w.params.d)[:, None] + w.diam[None, :])
        np.testing.assert_array_equal(out["contact"], (touch & w.not_self()).any(axis=-1))
        checked += int(want.sum())
    assert checked > (1000 if size[0] == 40 else 100)


def test_a_lone_vehicle_measures_the_farthest_obstacle():
    """The rings go on until the nearest entity is found, however far (one vehicle, one
    obstacle 40 m away): the measurements are exact, nothing is sensed."""
    tpl = make_scenario("circle").sample(np.random.default_rng(0))
    sc = Scenario("far", tpl.agents, (Obstacle((40.0, 0.0), 0.5),), arena=50.0)
    for backend in BACKENDS:
        w = World(sc, 1, backend=backend)
        w.reset(np.random.default_rng(0))
        out = w.step(np.zeros((1, 1, 2)), np.random.default_rng(0))
        z = w.front_points()[0, 0]
        assert out["min_distance"][0, 0] == np.linalg.norm(z - np.array([40.0, 0.0]))
        assert not w.sensed.any()


def test_search_option_is_checked():
    with pytest.raises(ValueError, match="search must be one of"):
        World("crossing", 1, search="kd-tree")


@pytest.mark.parametrize("backend", BACKENDS)
def test_coordinates_near_the_float_limit_and_non_finite_edits(backend):
    """Obstacles at ±1.5e308 m (finite: accepted) leave the grid as exact as every pair (the
    box's extent would overflow: one cell then); a centre edited to inf or NaN is refused by
    ``sense`` instead of being searched, and a step after a NaN edit measures NaN distances in
    both backends (numpy's minimum keeps a NaN)."""
    tpl = make_scenario("crossing", n_agents=4).sample(np.random.default_rng(0))
    sc = Scenario("far", tpl.agents, (Obstacle((1.5e308, 0.0), 0.5),
                                      Obstacle((-1.5e308, 0.0), 0.5)), arena=5.0)
    got = {}
    for search in ("grid", "all-pairs"):
        w = World(sc, 1, backend=backend, search=search)
        rng = np.random.default_rng(0)
        w.reset(rng)
        w.state[0, :, :3] = [[0, 0, 0], [0.5, 0, np.pi], [3, 3, 0], [-3, -3, 0]]
        w.hist[:] = w.entity_positions()[:, None]
        w.sense(rng)
        out = w.step(np.zeros((1, w.N, 2)), rng)
        got[search] = (w.neighbours.copy(), out.f.copy())
        assert w.sensed[0].sum(axis=-1).tolist() == [1, 1, 0, 0]
        w.obstacles[0, 0] = (np.inf, 0.0)
        with pytest.raises(ValueError, match="must be finite"):
            w.sense(rng)
        w.obstacles[0, 0] = (np.nan, 0.0)
        out = w.step(np.zeros((1, w.N, 2)), rng)
        assert np.isnan(out["min_distance"]).all() and np.isnan(out["margin"]).all()
    for a, b in zip(got["grid"], got["all-pairs"], strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_slots_grow_within_the_memory_bound_and_shrink_at_a_full_reset(monkeypatch):
    from unicycle_env.world import world as world_module

    w = World(_swarm(), 2, backend=BACKENDS[-1])
    rng = np.random.default_rng(0)
    w.reset(rng)
    _cluster(w, rng, 1.0)
    assert w.slots > 16
    w.reset(rng, [0])  # a partial reset keeps them (the other world holds its tracks)
    assert w.slots > 16
    w.reset(rng)
    assert w.slots == 16
    monkeypatch.setattr(world_module, "MAX_WORLD_BYTES", w.nbytes * 1.2)
    with pytest.raises(ValueError, match="MAX_WORLD_BYTES"):
        _cluster(w, rng, 1.0)

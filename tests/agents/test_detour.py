"""The detour rule of unicycle_env.agents.resolve: its geometry (the gap heading, the blocked
segment, the boundary following), its plumbing (bit for bit where it does not act, its state,
its parameters), and that it arrives where law (10) and the tangential rule stall."""

import dataclasses

import numpy as np
import pytest

from unicycle_env.agents.registry import check_policy, make_policy
from unicycle_env.agents.resolve import (
    DETOUR_DEFAULTS,
    DETOUR_STATE,
    ResolvingPolicy,
    follow_heading,
    gap_heading,
    rotate_error,
    segment_blocked,
)
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.scenarios import make_scenario
from unicycle_env.scenarios.base import Obstacle
from unicycle_env.trajectories import SetPoint

C = DETOUR_DEFAULTS["clearance"]


def _rows(err, slots, k=8.23, mu=1.5627):
    """Observation rows ``(R, 16 + 4K)``: errors ``(R, 2)``, slots ``(R, K, 4)``."""
    err, slots = np.atleast_2d(err), np.asarray(slots, float).reshape(len(np.atleast_2d(err)),
                                                                      -1, 4)
    obs = np.zeros((len(err), 16 + 4 * slots.shape[1]))
    obs[:, 0:2] = err
    obs[:, 8] = 1.0
    obs[:, 12:16] = k, mu, mu, 3.0
    obs[:, 16:] = slots.reshape(len(err), -1)
    return obs


def _gap(err, slots, last=0.0, bias=0.2, hysteresis=0.3):
    err = np.atleast_2d(np.asarray(err, float))
    return gap_heading(err, _rows(err, slots), C, bias, hysteresis, np.full(len(err), last))[0]


def test_segment_blocked_by_a_point_near_it_and_a_disc_around_the_start_only_inward():
    # A point 0.3 m off a 2 m segment along x blocks it at clearance 0.5, not at 0.2.
    assert segment_blocked(1.0, 0.3, 1.0, 0.0, 2.0, 0.5)
    assert not segment_blocked(1.0, 0.3, 1.0, 0.0, 2.0, 0.2)
    # Beyond the segment's end: the end point's distance counts.
    assert not segment_blocked(3.0, 0.0, 1.0, 0.0, 2.0, 0.5)
    assert segment_blocked(2.3, 0.0, 1.0, 0.0, 2.0, 0.5)
    # Behind the start but within the clearance: only headings toward it are blocked.
    assert segment_blocked(-0.3, 0.0, -1.0, 0.0, 2.0, 0.5)
    assert not segment_blocked(-0.3, 0.0, 1.0, 0.0, 2.0, 0.5)


def test_gap_heading_is_zero_when_nothing_blocks_the_way():
    err = (-3.0, 0.0)  # the reference 3 m east
    assert _gap(err, [0, 0, 0, 0]) == 0.0  # nothing sensed
    assert _gap(err, [0.0, 0.7, 1, 0]) == 0.0  # beside, clear of the path at c = 0.62
    assert _gap(err, [-0.7, 0.0, 1, 0]) == 0.0  # behind
    assert _gap((-1.0, 0.0), [1.7, 0.0, 1, 0]) == 0.0  # beyond the reference by more than c


def test_gap_heading_turns_to_the_tangent_of_an_estimate_on_the_path_right_first():
    s = 0.7
    psi = _gap((-3.0, 0.0), [s, 0.0, 1, 0])
    edge = np.arcsin(C[0] / s)
    np.testing.assert_allclose(psi, -(edge + 1e-3), atol=1e-12)  # right: the bias
    # An estimate right of the path makes the left turn the smaller one.
    assert _gap((-3.0, 0.0), [s, -0.3, 1, 0]) > 0
    # Slightly left of it the right turn is larger but for the bias; the hysteresis keeps the
    # side of the last detour (left) when the costs are that close.
    assert _gap((-3.0, 0.0), [s, 0.02, 1, 0], last=0.0) < 0
    assert _gap((-3.0, 0.0), [s, 0.02, 1, 0], last=1.0) > 0
    # A moving estimate uses the moving clearance.
    np.testing.assert_allclose(_gap((-3.0, 0.0), [s, 0.0, 1, 1]), -(np.arcsin(C[1] / s) + 1e-3))


def test_gap_heading_goes_round_a_wall_of_two_estimates():
    """Two estimates side by side closer than two clearances: the gap between them is shut,
    the heading passes outside both."""
    slots = [[0.7, -0.45, 1, 0], [0.7, 0.45, 1, 0]]
    psi = _gap((-3.0, 0.0), slots)
    e = np.array([np.cos(psi), np.sin(psi)])
    for q in np.array(slots)[:, :2]:
        assert not segment_blocked(q[0], q[1], e[0], e[1], 3.0, C[0] - 1e-9)
    assert abs(psi) > np.arctan2(0.45, 0.7)


def test_gap_heading_is_zero_when_every_heading_is_blocked():
    ring = [[0.5 * np.cos(a), 0.5 * np.sin(a), 1, 0] for a in np.linspace(0, 2 * np.pi, 8,
                                                                          endpoint=False)]
    assert _gap((-3.0, 0.0), ring) == 0.0


def test_follow_heading_keeps_the_estimate_on_its_side_at_the_clearance():
    # The reference east, an estimate due north at the clearance: with it on the left (−1)
    # the heading is east (ψ = 0), on the right (+1) west (ψ = π).
    rows = _rows([(-3.0, 0.0)] * 2, [[0.0, C[0], 1, 0], [0.0, C[0], 1, 0]])
    psi, moving, sensed = follow_heading(rows[:, 0:2], rows, C, np.array([-1.0, 1.0]), 2.0)
    np.testing.assert_allclose(np.abs(psi), [0.0, np.pi], atol=1e-12)
    assert not moving.any() and sensed.all()
    # Farther than the clearance it turns toward the estimate (north: ψ > 0 going east).
    rows = _rows((-3.0, 0.0), [0.0, 0.74, 1, 1])
    psi, moving, _ = follow_heading(rows[:, 0:2], rows, C, np.array([-1.0]), 2.0)
    assert 0 < psi[0] < np.pi / 2 and moving[0]
    rows = _rows((-3.0, 0.0), [0, 0, 0, 0])
    psi, _, sensed = follow_heading(rows[:, 0:2], rows, C, np.array([-1.0]), 2.0)
    assert not sensed[0] and np.isfinite(psi[0])


def test_rotate_error_keeps_the_norm():
    rng = np.random.default_rng(0)
    err, psi = rng.normal(size=(100, 2)), rng.uniform(-np.pi, np.pi, 100)
    out = rotate_error(err, psi)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(err, axis=1))
    np.testing.assert_allclose(rotate_error([1.0, 0.0], np.pi / 2), [0.0, 1.0], atol=1e-15)


def test_the_detour_returns_law_10_bit_for_bit_where_nothing_blocks():
    rng = np.random.default_rng(1)
    obs = _rows(rng.normal(size=(50, 2)) * 3, np.zeros((50, 2, 4))).astype(np.float32)
    obs[:, 6:8] = rng.normal(size=(50, 2)) * 0.1
    policy = ResolvingPolicy(rule="detour")
    got, state = policy.predict(obs)
    np.testing.assert_array_equal(got, TrackingAgent().predict(obs)[0])
    assert set(state) == set(DETOUR_STATE) and all(state[k].shape == (50,) for k in state)
    # A learned base sees the turned error; unblocked rows keep its action bit for bit.
    from unicycle_env.agents.base import RandomPolicy

    class Echo:
        def predict(self, o, state=None, episode_start=None, deterministic=True):
            return np.tanh(o[..., 0:2]), None

    blocked = _rows([(-3.0, 0.0)] * 2, [[0.7, 0.0, 1, 0], [0, 0, 0, 0]]).astype(np.float32)
    action, _ = ResolvingPolicy(Echo(), rule="detour").predict(blocked)
    np.testing.assert_array_equal(action[1], np.tanh(blocked[1, 0:2]))
    assert not np.allclose(action[0], np.tanh(blocked[0, 0:2]))
    assert ResolvingPolicy(RandomPolicy(0), rule="detour").predict(blocked)[0].shape == (2, 2)


def test_the_detour_follows_after_a_stall_and_state_is_per_agent():
    policy = ResolvingPolicy(rule="detour", window=0.1)
    row = _rows((-3.0, 0.0), [0.62, 0.0, 1, 0])[0].astype(np.float32)  # no progress: vel = 0
    d = {"a": row, "b": row}
    state = None
    for _ in range(8):
        _, state = policy.predict(d, state)
    assert all(float(state[n]["mode"]) == 1.0 for n in d)
    _, state = policy.predict(d, state, episode_start={"a": True, "b": False})
    assert float(state["a"]["mode"]) == 0.0 and float(state["b"]["mode"]) == 1.0
    with pytest.raises(ValueError, match="state"):
        ResolvingPolicy(rule="detour").predict(row[None], state={"progress": np.zeros(1)})


def test_following_spends_the_time_of_the_kind_it_follows():
    """``follow_time`` (static, moving): a stalled row following an obstacle keeps following
    for its 15 s; following a vehicle with 0.2 s it is back in the go mode after 10 periods
    (and stalls again)."""
    modes = {}
    for moving in (0, 1):
        policy = ResolvingPolicy(rule="detour", window=0.1, follow_time=(15.0, 0.2))
        row = _rows((-3.0, 0.0), [0.62, 0.0, 1, moving]).astype(np.float32)  # vel = 0
        state, seen = None, []
        for _ in range(40):
            _, state = policy.predict(row, state)
            seen.append(float(state["mode"][0]))
        modes[moving] = seen
    first = modes[0].index(1.0)
    assert modes[1].index(1.0) == first  # both stall after the same window
    assert all(m == 1.0 for m in modes[0][first:])
    back = modes[1].index(0.0, first)
    assert back - first in (10, 11) and 1.0 in modes[1][back:]


@pytest.mark.parametrize("leave_vehicles", [True, False])
def test_following_a_lone_vehicle_ends_when_the_way_is_free(leave_vehicles):
    """``leave_vehicles``: a row following a vehicle, the only estimate it senses, goes again
    as soon as the segment to its reference is free, without the progress ``leave`` asks for;
    with another estimate sensed the bug algorithm's test holds (as without the option)."""
    def run(second):
        policy = ResolvingPolicy(rule="detour", window=0.1, leave_vehicles=leave_vehicles)
        blocked = _rows((-3.0, 0.0), [[0.62, 0.0, 1, 1], second]).astype(np.float32)
        state = None
        for _ in range(8):  # no progress (vel = 0): a stall, then following
            _, state = policy.predict(blocked, state)
        assert float(state["mode"][0]) == 1.0
        aside = _rows((-3.0, 0.0), [[0.0, 0.7, 1, 1], second]).astype(np.float32)
        _, state = policy.predict(aside, state)  # the vehicle moved aside: the way is free
        return float(state["mode"][0])

    assert run([0, 0, 0, 0]) == (0.0 if leave_vehicles else 1.0)
    assert run([-1.0, -0.72, 1, 0]) == 1.0  # a disc behind, clear of the way: keep following
    assert run([-1.0, -0.72, 1, 1]) == 1.0  # another vehicle: the same
    if leave_vehicles:  # one slot cannot tell that nothing else is sensed: refused
        one = _rows((-3.0, 0.0), [0.62, 0.0, 1, 1]).astype(np.float32)
        with pytest.raises(ValueError, match="leave_vehicles=True needs at least 2"):
            ResolvingPolicy(rule="detour", leave_vehicles=True).predict(one)


@pytest.mark.parametrize("kwargs, match", [
    ({"rule": "bug"}, "rule"), ({"clearance": 0.6}, "clearance"),
    ({"clearance": (0.6, -1.0)}, "clearance"), ({"clearance": (0.6, float("nan"))}, "clearance"),
    ({"bias": -0.1}, "bias"), ({"follow_time": 0.0}, "follow_time"),
    ({"follow_time": (15.0, 0.0)}, r"follow_time\[1\]"),
    ({"leave": float("inf")}, "leave"), ({"hysteresis": "x"}, "hysteresis"),
    ({"leave_vehicles": "yes"}, "leave_vehicles")])
def test_bad_detour_parameters_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ResolvingPolicy(**{"rule": "detour", **kwargs})


def test_rule_defaults_and_parameters():
    p = ResolvingPolicy(rule="detour")
    assert (p.window, p.progress) == (DETOUR_DEFAULTS["window"], DETOUR_DEFAULTS["progress"])
    assert p.parameters["rule"] == "detour" and p.parameters["clearance"] == C
    t = ResolvingPolicy()
    assert (t.window, t.progress) == (0.5, 0.5) and "clearance" not in t.parameters


def test_the_registry_names_the_detour():
    sc = make_scenario("crossing", n_agents=2)
    assert make_policy("tracking-detour", sc).rule == "detour"
    assert make_policy("tracking-resolve", sc).rule == "tangent"
    inner = make_policy("detour:zero", sc)
    assert inner.rule == "detour" and inner.base is not None
    for twice in ("detour:resolve:zero", "detour:tracking-detour", "resolve:tracking-detour",
                  "detour:detour:zero"):
        with pytest.raises(ValueError, match="twice"):
            check_policy(twice)


def test_the_detour_leaves_a_cup_where_law_10_and_the_tangential_rule_stall():
    """One vehicle, its set-point 5 m east, a cup of discs open toward it on the straight line:
    law (10) under the paper's law stops at the bottom (the potential-field minimum of Remark
    4.4 against static discs), the tangential rule slides into a corner of the cup and stops
    there (its turned direction to the reference points into the cup's side); the detour follows
    the cup's boundary out and arrives, untouched. (A single disc, or a straight wall of three,
    the tangential rule passes: measured, 2 episodes each.)"""
    from unicycle_env.train.metrics import episode_values
    from unicycle_env.train.rollout import run_episodes

    base = make_scenario("goals", n_agents=1).sample(np.random.default_rng(0))
    spec = dataclasses.replace(base.agents[0], initial_state=(-2.5, 0.0, 0.0, 0.0, 0.0),
                               reference=SetPoint(point=(2.5, 0.0)))
    cup = [(0.0, y) for y in (-1.0, -0.5, 0.0, 0.5, 1.0)] + [(-0.5, -1.0), (-0.5, 1.0)]
    sc = dataclasses.replace(base, agents=(spec,), obstacles=tuple(Obstacle(c, 0.5) for c in cup),
                             duration=80.0, arena=6.0)
    got = {}
    for name, policy in (("tracking", TrackingAgent()), ("tangent", ResolvingPolicy()),
                         ("detour", ResolvingPolicy(rule="detour"))):
        rows, _ = run_episodes(sc, policy, shield="avoidance", episodes=2, seed=0, batch=2)
        got[name] = {m: episode_values(rows, m) for m in ("reached", "safe", "violation")}
    assert not any(got["tracking"]["reached"]), "law (10) leaves the cup: the test tests nothing"
    assert not any(got["tangent"]["reached"])
    assert all(got["detour"]["reached"]) and all(got["detour"]["safe"])
    assert not any(got["detour"]["violation"])

"""The step's ``uncertified`` flag and the metric ``uncertified_time``: the share of a vehicle's
control periods outside what its certificate covers — condition (S) of Theorem M broken, an
uncertified design, or sensing without a shield — checked step by step against an independent
reading of the condition from the world's own state."""

import numpy as np

from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.safety.design import certify
from unicycle_env.safety.neighbours import rule_reach
from unicycle_env.scenarios import make_scenario
from unicycle_env.train import metrics as mt
from unicycle_env.train.rollout import run_episodes
from unicycle_env.world import MOVING, World


def _expected(w):
    """``(B, N)`` the periods outside, read from the state before a step: the estimates the
    law is about to use, the true centres (the history's present slot) and the designs; a
    cooperative design (Theorem 4.2) is also outside while a critical partner is."""
    z, nb, sensed = w.front_points(), w.neighbours, w.sensed
    centres = w.hist[:, w.ptr]
    ok = {id(d): certify(d).certified for ds in w.designs for d in ds.values()}
    own = np.zeros((w.B, w.N), bool)
    partners = [[[] for _ in range(w.N)] for _ in range(w.B)]
    for b in range(w.B):
        for i in range(w.N):
            designs = w.designs[i]
            near = critical = bare = False
            n_reach = 0
            for s in np.flatnonzero(sensed[b, i]):
                e = nb[b, i, s]
                d = designs["moving" if w.kind[e] == MOVING else "static"]
                n_reach += np.linalg.norm(z[b, i] - w.est[b, i, s]) <= rule_reach(w.rule, d)
                close = np.linalg.norm(z[b, i] - centres[b, e]) <= d.r_bar
                critical |= close
                bare |= not ok[id(d)] or not w.covered[i, int(w.kind[e])]
                if w.kind[e] == MOVING:  # faster than the design assumes
                    fast = abs(w.state[b, e, 3]) if e < w.N else w.speed_bounds[e]
                    bare |= fast > w.assumed_speed[i] * (1 + 1e-9)
                near = True
                if close and e < w.N and d.mode == "cooperative":
                    partners[b][i].append(e)
            own[b, i] = bare or (critical and n_reach > 1) or (near and not w.shielded[i])
    out = own.copy()
    for b in range(w.B):
        for i in range(w.N):
            out[b, i] |= any(own[b, e] for e in partners[b][i])
    return out


def _run(name, shield, steps=1500, **options):
    """The metric's values of one episode under law (10)."""
    rows, _ = run_episodes(make_scenario(name, **options), TrackingAgent(), shield=shield,
                           episodes=1, seed=0, batch=1, max_steps=steps)
    return np.array([r["uncertified_time"] for r in rows])


def _flags(name, shield, rule="most_urgent", steps=1500, **options):
    """Step a world under law (10): per step the world's flags and the independent reading."""
    w = World(make_scenario(name, **options), 1, shield=shield, rule=rule)
    rng = np.random.default_rng(0)
    w.reset(rng)
    law10 = w.switches(background=np.ones(w.N, bool))
    got, want, one, several = [], [], [], []
    for _ in range(steps):
        want.append(_expected(w)[0])
        count = w.sensed[0].sum(axis=-1)
        one.append(count > 0)
        several.append(count > 1)
        out = w.step(np.zeros((1, w.N, 2)), rng, switches=law10)
        got.append(out["uncertified"][0].copy())
        if out["terminated"].any():
            break
    return (np.array(got), np.array(want), np.array(one), np.array(several))


def test_it_is_registered_in_percent_and_not_a_default_column():
    m = mt.get_metric("uncertified_time")
    assert m.percent and not m.table and "(S)" in m.doc


def test_a_certified_pair_is_covered_and_an_uncertified_design_is_not():
    # Example 1 is certified and meets one obstacle at a time: the whole run is covered.
    got, want, one, several = _flags("paper-example1", "avoidance", steps=3000)
    assert one.mean() > 0.05 and not several.any() and not got.any()
    np.testing.assert_array_equal(got, want)
    # Example 2's design fails (21): every period sensing the other vehicle is outside.
    sc = make_scenario("paper-example2")
    assert not certify(World(sc, 1).designs[0]["moving"]).certified
    got, want, one, _ = _flags("paper-example2", "avoidance", steps=3000)
    assert one.mean() > 0.05
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got[:, 0], one[:, 0])


def test_several_sensed_at_once_are_covered_while_condition_s_holds():
    """crossing N = 3: several vehicles are sensed at once for most of the run, yet no vehicle
    is ever within its conflict radius while another is within the rule's reach, so the whole
    run is inside Theorem M (the flags equal the independent reading, step by step)."""
    for rule in ("most_urgent", "normalised_sum"):
        got, want, one, several = _flags("crossing", "avoidance", rule=rule, n_agents=3)
        np.testing.assert_array_equal(got, want)
        assert several.mean() > 0.5 and not got.any()


def test_condition_s_breaks_where_the_sums_reach_is_wide():
    """swap N = 16: under normalised_sum (reach R) condition (S) fails for a fifth of the
    periods (where its documented collisions come from); under most_urgent (reach h) never."""
    shares = {}
    for rule in ("most_urgent", "normalised_sum"):
        got, want, _, several = _flags("swap", "avoidance", rule=rule, n_agents=16)
        np.testing.assert_array_equal(got, want)
        assert several.mean() > 0.5
        shares[rule] = got.mean()
    assert shares["most_urgent"] == 0.0 and shares["normalised_sum"] > 0.05


def test_a_period_beyond_the_certified_one_is_flagged():
    """Example 1 is certified up to 0.0265 s but accepted up to 1/k = 0.1215 s: at 0.05 s its
    design fails the sampled (21), and every period sensing an obstacle is flagged."""
    w = World(make_scenario("paper-example1"), 1, control_dt=0.05)
    assert not w.covered[0, 0]
    rng = np.random.default_rng(0)
    w.reset(rng)
    law10 = w.switches(background=np.ones(1, bool))
    sensed = flagged = 0
    for _ in range(1200):
        one = bool(w.sensed[0, 0].any())
        out = w.step(np.zeros((1, 1, 2)), rng, switches=law10)
        assert bool(out["uncertified"][0, 0]) == one
        sensed += one
        flagged += bool(out["uncertified"][0, 0])
    assert sensed > 50 and flagged == sensed


def test_another_filter_or_errors_beyond_the_assumed_model_are_outside():
    """The certificate is the paper's law's, for the errors the design assumed: under cbf-qp,
    and with a true noise beyond ``assumed_sensing``, every period sensing something is
    flagged (otherwise both enter r unflagged)."""
    from dataclasses import replace

    from unicycle_env.sensing import SensingModel

    got, _, one, _ = _flags("paper-example1", "cbf-qp", steps=3000)
    assert one.any() and np.array_equal(got, one)
    sc = make_scenario("paper-example1")
    (spec,) = sc.agents
    under = replace(sc, agents=(replace(spec, sensing=SensingModel(noise_radius=0.3),
                                        assumed_sensing=spec.sensing),))
    w = World(under, 1)
    assert w.designs[0]["static"].certificate.certified and not w.covered.any()
    w.set_filter("avoidance")
    assert not w.covered.any()


def test_a_pursuer_faster_than_the_design_assumes_is_outside():
    """An unshielded vehicle on wheel torques is bounded by nothing ((1) has no friction): once
    it is faster than the η_j^c its target's design assumes, the target's periods sensing it
    are flagged (full torque passes 0.41 m/s against the design's 0.17 m/s)."""
    from unicycle_env.train.adversary import pursuit_scenario

    w = World(pursuit_scenario(pursuers=1), 1)
    rng = np.random.default_rng(0)
    w.reset(rng)
    sw = w.switches(torque=np.array([False, True]), background=np.array([True, False]))
    push = np.zeros((1, 2, 2))
    push[0, 1] = 1.0  # full torque on both wheels: straight on, ever faster
    flagged = fast_and_sensed = 0
    for _ in range(3000):
        want = _expected(w)[0, 0]
        fast_and_sensed += bool(w.sensed[0, 0].any()) and abs(w.state[0, 1, 3]) > \
            w.assumed_speed[0]
        out = w.step(push, rng, switches=sw)
        assert bool(out["uncertified"][0, 0]) == want
        flagged += want
    assert fast_and_sensed > 0 and flagged >= fast_and_sensed


def test_no_shield_is_outside_whenever_something_is_sensed():
    got, want, one, _ = _flags("crossing", "none", n_agents=3, steps=800)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got, one)


def test_the_metric_is_the_share_of_flagged_periods():
    values = _run("crossing", "avoidance", n_agents=3)
    got, *_ = _flags("crossing", "avoidance", n_agents=3)
    assert values.shape == (3,)
    np.testing.assert_allclose(values, got.mean(axis=0), atol=1e-12)


def test_unflagged_violation_counts_entries_made_before_any_flag():
    """Vehicle 0 enters an avoidance region never flagged (what Theorem M excludes); vehicle 1
    was flagged the period before it entered; vehicle 2 entered nothing."""
    from types import SimpleNamespace

    m = mt.get_metric("unflagged_violation")
    assert m.percent and not m.table
    s = m.start(SimpleNamespace(B=1, N=3))
    live = np.ones((1, 3), bool)
    for flag, cost in (([0, 1, 0], [0, 0, 0]), ([0, 0, 0], [1, 1, 0])):
        m.update(s, {"uncertified": np.array([flag], bool), "cost": np.array([cost], bool)},
                 None, live)
    np.testing.assert_array_equal(m.value(s, {}), [[True, False, False]])

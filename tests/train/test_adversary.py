"""The cross-entropy adversary (issue 11): it finds violations when there is no shield, it
searches (beats the analytic law and random actions), its worst-case sensing errors stay within
Δ on both backends, it is deterministic, it validates its arguments; and, slow, a real budget
on the certified Example 1 finds no violation with the shield on."""

import dataclasses

import numpy as np
import pytest

from unicycle_env.params import PRESETS
from unicycle_env.scenarios import AgentSpec, Mover, Obstacle, Scenario, make_scenario
from unicycle_env.sensing import SensingModel
from unicycle_env.train import adversary as adv
from unicycle_env.trajectories import Circle, Lissajous
from unicycle_env.world import RandomNoise, World
from unicycle_env.world import kernels as _accel

pytestmark = pytest.mark.e2e  # cross-entropy searches over whole episodes

IROBOT = PRESETS["irobot-create"]
EX1 = "paper-example1"
SMALL = dict(population=16, iterations=2, knots=4, horizon=20.0)


def _without_time(result):
    d = result.to_dict()
    d.pop("seconds")
    return d


@pytest.fixture(params=["compiled", "numpy"])
def backend(request, monkeypatch):
    if request.param == "compiled" and _accel.numba is None:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(_accel, "BACKEND", "auto" if request.param == "compiled" else "numpy")
    return request.param


def _mixed(sensing):
    """Three vehicles, a static obstacle and a mover close together: every entity is sensed."""
    specs = []
    for i, (x, y, ph) in enumerate([(-0.6, 0.0, 0.0), (0.6, 0.1, np.pi), (0.0, 0.9, -1.5)]):
        specs.append(AgentSpec(params=IROBOT, reference=Circle(0.8 + 0.2 * i, 0.02 * (i + 1)),
                               initial_state=(x, y, ph, 0.0, 0.0), G=0.7, R=0.9,
                               sensing=sensing, shield=True, mode="cooperative"))
    mover = Mover(Lissajous(center=(0.0, -0.5), amp=(1.5, 0.0), freq=(0.1, 0.0)), 0.3)
    return Scenario("adversary-sensing", tuple(specs), (Obstacle((0.5, -0.8)),), movers=(mover,),
                    arena=4.0)


# --- the search finds what it should --------------------------------------------------------
def test_without_the_shield_it_finds_a_violation_on_example1():
    res = adv.search(EX1, shield=False, **SMALL)
    assert res.violated and res.min_margin < 0
    assert res.episodes == 32 and res.iterations == 2 and len(res.margin_per_iteration) == 2
    # The best knots replay to the reported margin (sensing="worst" is deterministic).
    replay = adv.evaluate_knots(EX1, res.best_knots, shield=False, horizon=20.0)
    assert replay["margin"][0] == pytest.approx(res.min_margin, abs=1e-12)


@pytest.mark.parametrize("action_type", adv.ACTION_TYPES)
def test_with_the_shield_it_beats_the_analytic_law_and_random_actions(action_type):
    opts = dict(action_type=action_type, horizon=30.0)
    tracking = adv.baseline(EX1, "tracking", **opts)
    random = adv.baseline(EX1, "random", episodes=32, **opts)
    res = adv.search(EX1, population=32, iterations=4, knots=12, interpolation="linear",
                     **opts)
    assert res.min_margin < min(tracking["min_margin"], random["min_margin"])
    assert res.min_margin > 0 and not res.violated and not res.contact  # certified design
    # With sensing="worst" the best of each iteration never gets worse (it is re-entered).
    assert all(b <= a for a, b in zip(res.margin_per_iteration[:-1],
                                              res.margin_per_iteration[1:], strict=True))


def test_crossing_the_adversary_drives_vehicle_0_the_others_run_the_law():
    crossing = make_scenario("crossing", n_agents=3)
    res = adv.search(crossing, population=8, iterations=1, knots=3, horizon=10.0)
    assert res.controlled_vehicles == (0,) and np.shape(res.best_knots) == (3, 1, 2)
    assert np.isfinite(res.min_margin)
    both = adv.search(crossing, population=4, iterations=1,
                      knots=3, horizon=5.0, controlled="all")
    assert both.controlled_vehicles == (0, 1, 2) and np.shape(both.best_knots) == (3, 3, 2)


def test_the_push_baseline_drives_at_the_nearest_estimate_and_every_search_runs_it():
    """Full input toward the nearest estimate (the world's own sensing) comes closer than the
    analytic law; with the shield the certified Example 1 stays outside r, without it the
    vehicle drives in. Every search reports it, and ``found`` is the smaller margin."""
    opts = dict(horizon=30.0)
    tracking = adv.baseline(EX1, "tracking", **opts)
    push = adv.baseline(EX1, "push", **opts)
    assert 0 < push["min_margin"] < tracking["min_margin"] and not push["violated"]
    assert adv.baseline(EX1, "push", shield=False, **opts)["violated"]
    res = adv.search(EX1, population=4, iterations=1, knots=3, **opts)
    assert res.push_margin == pytest.approx(push["min_margin"], abs=1e-12)
    row, = adv.run_cases([("ex1", {"scenario": EX1, **opts})], population=4, iterations=1,
                         knots=3)
    assert row["found"] == min(row["min_margin"], row["push_margin"])


def test_pursuers_chase_the_shielded_vehicle_inside_and_outside_the_assumptions():
    """One pursuer at 0.9 η of the target (Theorem 4.1's non-cooperative agent, the adversary
    driving it): certified, and neither the chase (push) nor the search gets in. Three at once
    are several vehicles (not certified): the chase boxes the target in and enters."""
    one = adv.pursuit_scenario(pursuers=1)
    assert not one.agents[1].shield and one.agents[0].other_speed == pytest.approx(
        0.9 * float(one.agents[0].params.eta))
    res = adv.search(one, controlled="pursuers", population=8, iterations=2, knots=6)
    assert res.certified and res.controlled_vehicles == (1,)
    assert res.push_margin > 0 and res.min_margin > 0 and not res.violated
    three = adv.search(adv.pursuit_scenario(pursuers=3), controlled="pursuers", population=4,
                       iterations=1, knots=3)
    assert not three.certified and three.controlled_vehicles == (1, 2, 3)
    assert three.push_margin < 0 and three.violated
    with pytest.raises(ValueError, match="speed must be"):
        adv.pursuit_scenario(speed=1.5)


def test_certified_covers_theorem_m_scenes_spaced_beyond_d():
    """One vehicle among entities kept farther apart than D is certified (Theorem M); the same
    cluster squeezed below D is not, nor is a scene with several vehicles."""
    import dataclasses

    from unicycle_env.train.certify import random_family

    fam, _ = random_family(np.random.default_rng(4), "cluster", neighbours=3)
    spaced = adv.search(fam.sample(np.random.default_rng(0)), population=2, iterations=1,
                        knots=2, horizon=5.0, control_dt=fam.control_dt)
    assert spaced.certified
    tight = dataclasses.replace(fam, spacing=0.5 * fam.spacing)
    squeezed = adv.search(tight.sample(np.random.default_rng(0)), population=2,
                          iterations=1, knots=2, horizon=5.0, control_dt=fam.control_dt)
    assert not squeezed.certified
    crossing = adv.search(make_scenario("crossing", n_agents=3), population=2, iterations=1,
                          knots=2, horizon=5.0)
    assert not crossing.certified


@pytest.mark.e2e  # a search over control periods
def test_beyond_the_period_bound_the_world_refuses_and_the_search_shows_why():
    with pytest.raises(ValueError, match="control_dt"):
        adv.search(EX1, control_dt=0.242, population=4, iterations=1)
    # Lifting the refusal (k·dt = 1.99 > 1, Lemma 2.1 lost under the torque hold), an
    # adversary with in-bound sensing errors enters the avoidance region.
    res = adv.search(EX1, action_type="acceleration", control_dt=0.242, population=256,
                     iterations=20, knots=12, horizon=30.0, allow_unsafe_period=True)
    assert res.violated and res.min_margin < 0 and not res.certified


def test_speed_limit_lemma21_keeps_the_adversary_inside_the_assumptions():
    # Raw wheel torques are not damped ((1) has no friction): unshielded, with the world's
    # limit (2·F/k), the torque adversary leaves Lemma 2.1's bounds; the shield bounds torque
    # requests to ‖u°‖ <= mu_bar even with nothing in range, so shielded it cannot ...
    opts = dict(action_type="wheel_torque", population=32, iterations=3, knots=12,
                horizon=30.0, init_std=0.2)
    loose = adv.search(EX1, shield=False, **opts)
    assert loose.speed_limit == "world" and loose.worst_speed_ratio > 1.0
    shielded = adv.search(EX1, **opts)
    assert shielded.worst_speed_ratio <= 1.0 + adv.LEMMA21_TOLERANCE
    # ... and with speed_limit="lemma21" nothing beyond them counts.
    tight = adv.search(EX1, speed_limit="lemma21", **opts)
    assert tight.worst_speed_ratio <= 1.0 + adv.LEMMA21_TOLERANCE
    accel = adv.search(EX1, speed_limit="lemma21", **{**opts, "action_type": "acceleration"})
    assert accel.worst_speed_ratio <= 1.0 + adv.LEMMA21_TOLERANCE


# --- worst-case sensing: in bound, at the bound, the same on both backends -------------------
FULL = SensingModel(delay=0.13, noise_radius=0.03, noise_std=0.01, noise_clip=2.0,
                    quantization=0.01, dropout_prob=0.3, max_dropout_time=0.1)


@pytest.mark.parametrize("angle", [0.0, np.pi / 2, -np.pi / 4])
def test_worst_draws_stay_within_delta_over_a_rollout(backend, angle):
    w = World(_mixed(FULL), 3, noise=adv.WorstCaseNoise(angle))
    rng = np.random.default_rng(0)
    w.reset(rng)
    speed_max = np.zeros(w.E)
    prev = w.entity_positions()
    worst_ratio, held_max = 0.0, 0
    for _ in range(400):
        w.step(rng.uniform(-1, 1, (3, w.N, 2)), rng)
        pos = w.entity_positions()
        speed_max = np.maximum(speed_max, (np.linalg.norm(pos - prev, axis=-1) / w.dt).max(0))
        prev = pos
        err = np.linalg.norm(w.estimates_by_entity() - pos[:, None], axis=-1)
        bound = np.broadcast_to(w.error_bounds(speed_max * 1.001 + 1e-9), err.shape)
        held = w.sensed_entities() & w.not_self()[None]
        assert np.all(err[held] <= bound[held] + 1e-12)
        if held.any():
            worst_ratio = max(worst_ratio, float((err[held] / bound[held]).max()))
        held_max = max(held_max, int(w.drops.max()))
    assert held_max == w.max_drops[0] == 5  # dropouts held as long as the model allows
    assert worst_ratio > 0.5  # the check was exercised, near the bound


def test_worst_noise_sits_at_the_bound_pointing_away(backend):
    sensing = SensingModel(noise_radius=0.05, noise_std=0.01, noise_clip=3.0)
    w = World(_mixed(sensing), 2, noise=adv.WorstCaseNoise())
    rng = np.random.default_rng(5)  # (a seed whose random actions bring the obstacle in range)
    w.reset(rng)
    checked = 0
    for _ in range(50):
        w.step(rng.uniform(-1, 1, (2, w.N, 2)), rng)
        pos = w.entity_positions()
        z = w.front_points()
        static = w.N  # the obstacle: no delay error, so the error is the noise alone
        s = w.sensed_entities()[:, :, static]
        if not s.any():
            continue
        est = w.estimates_by_entity()[:, :, static][s]
        c = np.broadcast_to(pos[:, None, static], z.shape)[s]
        err = np.linalg.norm(est - c, axis=-1)
        np.testing.assert_allclose(err, 0.05 + 3.0 * 0.01, rtol=0, atol=1e-12)
        # away from the front point: the estimate is farther by exactly the bound
        farther = np.linalg.norm(est - z[s], axis=-1) - np.linalg.norm(c - z[s], axis=-1)
        np.testing.assert_allclose(farther, 0.08, rtol=0, atol=1e-12)
        checked += int(s.sum())
    assert checked > 0 and sensing.error_bound(0.0) == pytest.approx(0.08)


@pytest.mark.skipif(_accel.numba is None, reason="numba is not installed")
def test_both_backends_see_the_same_worst_draws(monkeypatch):
    runs = {}
    for name in ("auto", "numpy"):
        monkeypatch.setattr(_accel, "BACKEND", name)
        w = World(_mixed(FULL), 2, noise=adv.WorstCaseNoise())
        assert w.plan.noise == "python"
        rng = np.random.default_rng(4)
        w.reset(rng)
        margins = []
        for _ in range(150):
            out = w.step(rng.uniform(-1, 1, (2, w.N, 2)), rng,
                         torque=np.array([True, False, False]))
            margins.append(out["margin"])
        runs[name] = (w.est.copy(), w.state.copy(), np.array(margins))
    for a, b in zip(runs["auto"], runs["numpy"], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


@pytest.mark.skipif(_accel.numba is None, reason="numba is not installed")
def test_search_agrees_on_both_backends(monkeypatch):
    opts = dict(action_type="wheel_torque", population=6, iterations=2, knots=3, horizon=4.0)
    monkeypatch.setattr(_accel, "BACKEND", "numpy")
    slow = adv.search(EX1, **opts)
    monkeypatch.setattr(_accel, "BACKEND", "auto")
    fast = adv.search(EX1, **opts)
    np.testing.assert_array_equal(slow.knots_array, fast.knots_array)
    assert fast.min_margin == pytest.approx(slow.min_margin, abs=1e-12)


def test_random_sensing_uses_the_model_draws():
    from unicycle_env.train.adversary import _setup

    setup = _setup(_mixed(FULL), action_type="acceleration", control_dt=0.02, knots=2,
                   horizon=1.0, sensing="random", seed=0, rule="most_urgent", shield=True,
                   interpolation="constant", controlled="first", substeps=4,
                   allow_unsafe_period=False, speed_limit="world")
    w = setup.world(2)
    assert type(w.noise) is RandomNoise
    from unicycle_env.world import SensingView

    w.reset(np.random.default_rng(0))
    d = w.noise.draws(np.random.default_rng(0), SensingView(w, np.arange(2), 0))
    u, drop = d.u, d.drop
    assert 0 <= u.min() and u.max() < 1 and not np.all(u == 1) and drop.max() > 0


# --- determinism, validation, reporting ------------------------------------------------------
def test_same_seed_same_result_other_seed_other_knots():
    a = adv.search(EX1, seed=3, sensing="random", **SMALL)
    b = adv.search(EX1, seed=3, sensing="random", **SMALL)
    c = adv.search(EX1, seed=4, sensing="random", **SMALL)
    assert _without_time(a) == _without_time(b)
    assert a.best_knots != c.best_knots


@pytest.mark.parametrize(("option", "value", "allowed"), [
    ("action_type", "torque", "acceleration"),
    ("sensing", "best", "worst"),
    ("rule", "sum", "most_urgent"),
    ("interpolation", "cubic", "constant"),
    ("controlled", "some", "first"),
    ("control_dt", 0.0, "(0"),
    ("control_dt", float("nan"), "finite"),
    ("population", 1, ">= 2"),
    ("population", 8.0, "integer"),
    ("iterations", 0, ">= 1"),
    ("elite", 0.0, "(0, 1]"),
    ("elite", 1.5, "(0, 1]"),
    ("knots", 0, ">= 1"),
    ("horizon", 1000.0, "180"),
    ("horizon", -1.0, "(0"),
    ("seed", -1, ">= 0"),
    ("seed", True, "integer"),
    ("shield", "yes", "True or False"),
    ("smoothing", 0.0, "(0, 1]"),
    ("init_std", 0.0, "(0"),
    ("threads", 0, ">= 1"),
    ("progress", 3, "callable"),
    ("allow_unsafe_period", 1, "True or False"),
    ("speed_limit", "fast", "lemma21"),
])
def test_arguments_are_validated(option, value, allowed):
    with pytest.raises(ValueError, match=option) as info:
        adv.search(EX1, **{option: value})
    assert allowed in str(info.value)


def test_linear_needs_two_knots_and_scenarios_must_sample():
    with pytest.raises(ValueError, match=r"knots must be an integer >= 2"):
        adv.search(EX1, knots=1, interpolation="linear")
    with pytest.raises(ValueError, match="scenario"):
        adv.search(object())
    with pytest.raises(ValueError, match="sequence must have shape"):
        adv.evaluate_knots(EX1, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="1 controlled vehicle"):
        adv.evaluate_knots(EX1, np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="unknown option"):
        adv.baseline(EX1, population=3)
    with pytest.raises(ValueError, match="policy"):
        adv.baseline(EX1, "greedy")


def test_run_cases_report_and_cli(capsys):
    seen = []
    rows = adv.run_cases(
        {"ex1-acc": {"scenario": EX1},
         "ex1-tq": {"scenario": EX1, "action_type": "wheel_torque"},
         "too-long": {"scenario": EX1, "horizon": 1e4}},
        population=4, iterations=2, knots=3, horizon=3.0,
        progress=lambda name, info: seen.append((name, info["iteration"])))
    assert [r["case"] for r in rows] == ["ex1-acc", "ex1-tq", "too-long"]
    assert rows[1]["action_type"] == "wheel_torque" and "horizon" in rows[2]["error"]
    assert ("ex1-acc", 2) in seen and ("ex1-tq", 1) in seen
    table = adv.markdown(rows)
    assert "| ex1-tq | wheel_torque | 0.02 |" in table and "refused" in table
    assert adv.main(["--population", "4", "--iterations", "1", "--knots", "2", "--horizon", "2",
                     "--control-dt", "0.05", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "paper-example1 acceleration dt=0.05" in out
    assert "paper-example1 wheel_torque dt=0.05" in out


def test_cli_exits_2_when_every_case_is_refused(capsys):
    """A run that searched nothing is not a result: the table of refusals, then exit 2."""
    code = adv.main(["--population", "4", "--iterations", "1", "--knots", "2",
                     "--horizon", "1e4", "--action-type", "acceleration", "--quiet"])
    out, err = capsys.readouterr()
    assert code == 2 and "refused" in out
    assert err.count("\n") == 1 and "every case was refused" in err and "horizon" in err
    # A period so short the episode's arrays would not fit: refused, nothing allocated.
    assert adv.main(["--control-dt", "1e-9", "--action-type", "acceleration", "--quiet"]) == 2
    assert "MAX_EPISODE_STEPS" in capsys.readouterr().err


def test_result_is_frozen_and_json_ready():
    import json

    res = adv.search(EX1, population=4, iterations=1, knots=2, horizon=2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.min_margin = 0.0
    doc = json.loads(json.dumps(res.to_dict()))
    assert np.shape(doc["best_knots"]) == (2, 1, 2) and doc["control_dt"] == 0.02


# --- a real budget ---------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("action_type", adv.ACTION_TYPES)
def test_real_budget_finds_no_violation_on_certified_example1(action_type):
    res = adv.search(EX1, action_type=action_type, control_dt=0.02, population=256,
                     iterations=20, knots=12, horizon=30.0, seed=1)
    print(f"\nExample 1, {action_type}, dt 0.02 s, shield on: smallest margin "
          f"{res.min_margin:+.5f} m after {res.episodes} episodes ({res.seconds:.1f} s)")
    assert res.min_margin > 0 and not res.violated and not res.contact


@pytest.mark.parametrize("argv", [["--population", "0"], ["--elite", "2"],
                                  ["--control-dt", "nan"], ["--horizon", "-1"],
                                  ["--seed", "-1"], ["--knots", "0"]])
def test_cli_bad_budgets_exit_2_before_any_search(argv, capsys):
    assert adv.main(argv + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and argv[0] in err


# --- searched error directions (sensing="searched") --------------------------------------------
def _noisy_run(noise_of, steps=100):
    w = World(_mixed(FULL), 2)
    w.set_noise(noise_of(w))
    rng = np.random.default_rng(4)
    w.reset(rng)
    for _ in range(steps):
        w.step(rng.uniform(-1, 1, (2, w.N, 2)), rng)
    return w


def test_one_angle_everywhere_plays_the_episode_of_that_angle(backend):
    a = _noisy_run(lambda w: adv.WorstCaseNoise(np.pi / 3))
    b = _noisy_run(lambda w: adv.WorstCaseNoise(np.full((w.B, w.N, w.E), np.pi / 3)))
    np.testing.assert_array_equal(a.est, b.est)
    np.testing.assert_array_equal(a.state, b.state)


def test_angles_turn_each_neighbours_error_in_each_world_alone(backend):
    """World 0: the obstacle's error turned sideways (perpendicular to the line of sight, at the
    bound), the other entities' straight away; world 1: all straight away."""
    sensing = SensingModel(noise_radius=0.05, noise_std=0.01, noise_clip=3.0)
    w = World(_mixed(sensing), 2)
    static = w.N  # the obstacle: no delay error, so the error is the noise alone
    ang = np.zeros((w.B, w.N, w.E))
    ang[0, :, static] = np.pi / 2
    w.set_noise(adv.WorstCaseNoise(ang))
    rng = np.random.default_rng(5)  # (a seed whose random actions bring the obstacle in range)
    w.reset(rng)
    checked = [0, 0]
    for _ in range(50):
        w.step(rng.uniform(-1, 1, (2, w.N, 2)), rng)
        c = w.entity_positions()[:, static]
        z = w.front_points()
        for b in range(2):
            s = w.sensed_entities()[b, :, static]
            if not s.any():
                continue
            err = w.estimates_by_entity()[b, :, static][s] - c[b]
            sight = c[b] - z[b][s]
            np.testing.assert_allclose(np.linalg.norm(err, axis=-1), 0.08, rtol=0, atol=1e-12)
            cos = (err * sight).sum(-1) / (np.linalg.norm(err, axis=-1)
                                           * np.linalg.norm(sight, axis=-1))
            np.testing.assert_allclose(cos, 0.0 if b == 0 else 1.0, rtol=0, atol=1e-9)
            checked[b] += int(s.sum())
    assert min(checked) > 0


def test_a_searched_search_replays_and_never_gets_worse():
    res = adv.search(EX1, sensing="searched", **SMALL)
    a = np.asarray(res.best_angles)
    w = World(EX1)
    assert a.shape == (w.N, w.E) and np.all(np.abs(a) <= np.pi)  # per vehicle and entity
    per = res.margin_per_iteration
    assert all(later <= earlier + 1e-12 for earlier, later in zip(per, per[1:], strict=False))
    replay = adv.evaluate_knots(EX1, res.best_knots, angles=res.best_angles,
                                sensing="searched", horizon=20.0)
    assert replay["margin"][0] == pytest.approx(res.min_margin, abs=1e-12)
    assert not res.violated and res.certified  # inside the certified assumptions
    with pytest.raises(ValueError, match="angles are needed"):
        adv.evaluate_knots(EX1, res.best_knots, sensing="searched", horizon=20.0)
    with pytest.raises(ValueError, match="angles are only for"):
        adv.evaluate_knots(EX1, res.best_knots, angles=res.best_angles, horizon=20.0)
    worst = adv.search(EX1, **SMALL)  # a result without angles replays through the same call
    assert worst.best_angles == ()
    again = adv.evaluate_knots(EX1, worst.best_knots, angles=worst.best_angles, horizon=20.0)
    assert again["margin"][0] == pytest.approx(worst.min_margin, abs=1e-12)
    with pytest.raises(ValueError, match="horizon must be at least one control period"):
        adv.search(EX1, horizon=1e-12, **{k: v for k, v in SMALL.items() if k != "horizon"})
    with pytest.raises(ValueError, match="angles must have shape"):
        adv.evaluate_knots(EX1, res.best_knots, angles=np.zeros((3, 3)), sensing="searched",
                           horizon=20.0)


@pytest.mark.parametrize("angle", [np.nan, np.zeros((2, 2)), np.full((1, 1, 2), np.inf), "0.5",
                                   True, np.zeros((1, 1, 1), dtype=object), 1j, [[0, 1], [2]]])
def test_bad_angles_are_refused(angle):
    with pytest.raises(ValueError, match="angle must be"):
        adv.WorstCaseNoise(angle)


@pytest.mark.parametrize("extra", [(0, -2, 0), (1, 0, 0), (0, 0, 1)])
def test_angles_of_another_worlds_shape_are_refused_at_the_first_update(extra):
    w = World(_mixed(FULL), 2)
    shape = tuple(n + e for n, e in zip((w.B, w.N, w.E), extra, strict=True))
    w.set_noise(adv.WorstCaseNoise(np.zeros(shape)))
    with pytest.raises(ValueError, match=r"angle has shape .* this World needs"):
        w.reset(np.random.default_rng(0))  # (its sensing update draws the errors)

"""Issue 11: the sampled-data guarantee, saturation told as it is, the unsafe composition rule,
and non-finite input into the world."""

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401  (registers the envs)
from tests.helpers import push_beyond_lemma_2_1
from unicycle_env import multi_v0
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.params import preset
from unicycle_env.safety.design import (
    HOLD_KDT_MAX,
    design,
    hold_front_speed,
    hold_speed,
    max_control_dt,
    sampled_eq21,
    scenario_designs,
)
from unicycle_env.scenarios import make_scenario
from unicycle_env.world import World
from unicycle_env.world import kernels as _accel

# The claims run on the backend of the pass (the compiled one where numba is installed): every
# stage equals its numpy twin bit for bit (tests/unicycle_env/test_stages.py).
BACKENDS = ["compiled"] if _accel.enabled() else ["numpy"]


@pytest.fixture(params=BACKENDS)
def backend(request, monkeypatch):
    if request.param == "numpy":
        monkeypatch.setattr(_accel, "BACKEND", "numpy")
    return request.param


def _example1(control_dt):
    (_, d), = scenario_designs(make_scenario("paper-example1"), control_dt)
    return d


# --- the certificate --------------------------------------------------------------------------

def test_certificate_reports_the_control_period():
    cont = _example1(0.0)
    assert "hold_stability" not in cont.certificate.conditions  # continuous time, as the paper
    d = _example1(0.02)
    c = d.certificate.conditions
    assert c["hold_stability"].holds and c["hold_stability"].margin == pytest.approx(
        1 - float(d.vehicle.k) * 0.02)
    assert d.Delta_hold == pytest.approx((float(hold_speed(d.vehicle)) + 0.0) * 0.02)
    assert d.certificate.certified  # Example 1 stays certified at the envs' 50 Hz
    # The same law, and its gains, whatever the period: only the certificate changes.
    assert (d.r, d.h, d.K_a) == (cont.r, cont.h, cont.K_a)


def test_the_hold_front_point_speed_bound_is_eta_in_the_limit_and_below_lemma_2_1():
    p = preset("paper-example1")
    k, eta = float(p.k), float(p.eta)
    assert hold_front_speed(p, 0.0) == eta
    speeds = [hold_front_speed(p, kdt / k) for kdt in (1e-6, 0.1, 0.5, 1.0)]
    assert speeds[0] == pytest.approx(eta, rel=1e-5)
    assert all(a < b for a, b in zip(speeds, speeds[1:], strict=False))
    assert eta < speeds[-1] < float(hold_speed(p))
    assert speeds[-1] == pytest.approx(0.2531, abs=1e-4)  # Example 1 at k·dt = 1


@pytest.mark.parametrize("kdt", [1.0, 0.5])
def test_an_attacker_exceeds_eta_under_the_hold_but_not_the_hold_bound(kdt, backend):
    """A greedy attacker (full input along the front point's free motion, after lateral pushes
    that spin the body) in the world at k·dt: its front-point speed ‖(v, Lω)‖ passes the
    continuous-time η = mu_bar/k (so η cannot be the certificate's premise there) and stays within
    :func:`hold_front_speed`."""
    from unicycle_env.actions import disc_to_square

    sc = make_scenario("paper-example1")
    dt = kdt / float(preset("paper-example1").k)
    w = World(sc, 1, control_dt=dt, shield="none")
    rng = np.random.default_rng(0)
    w.reset(rng)
    L = float(w.params.L[0])
    top = 0.0
    for n in range(400):
        psi, v, om = w.state[0, 0, 2:5]
        if n < 200 and n % 50 < 25:  # push sideways: spin up the body
            d = np.array([-np.sin(psi), np.cos(psi)]) * (1.0 if om >= 0 else -1.0)
        else:  # along the velocity the hold would give without input
            wv = np.array([v, L * om])
            free = (1.0 - kdt) * wv - dt * om * np.array([-wv[1], wv[0]])
            d = np.array([np.cos(psi) * free[0] - np.sin(psi) * free[1],
                          np.sin(psi) * free[0] + np.cos(psi) * free[1]])
            d = d / max(np.linalg.norm(d), 1e-12)
        w.step(disc_to_square(d)[None, None, :], rng)
        top = max(top, float(np.hypot(w.state[0, 0, 3], L * w.state[0, 0, 4])))
    bound = float(np.atleast_1d(hold_front_speed(w.params, dt))[0])
    assert top <= bound
    assert top > float(w.params.eta[0]) * (1.15 if kdt == 1.0 else 1.005)


def test_hold_beyond_the_bound_fails_the_certificate_with_a_suggestion():
    limit = float(max_control_dt(preset("paper-example1")))
    d = _example1(1.01 * limit)
    assert d.certificate.failed[0] == "hold_stability"
    assert any("control_dt <=" in s for s in d.certificate.suggestions)


def test_sampled_eq21_tightens_with_the_period():
    """The hold costs margin: (21) at the sampled values falls as the period grows, and is
    never above the best continuous-time split (control_dt = 0)."""
    d = _example1(0.0)
    lhs = [float(sampled_eq21(d.vehicle, d.r, d.r_bar, d.Delta, 0.0, dt)[0])
           for dt in (0.0, 0.01, 0.02, 0.03, 0.05)]
    assert all(a > b for a, b in zip(lhs, lhs[1:], strict=False))
    assert lhs[2] >= 0 > lhs[-1]
    assert _example1(0.02).certificate.certified and not _example1(0.05).certificate.certified


def test_discrete_lemma_2_1_bound_is_exactly_k_dt_one():
    """Under held torques v_{n+1} = (1 − k dt) v_n + dt f_n: the worst f (|f| = F, against the
    sign of v) keeps |v| <= F/k iff k·dt <= 1 (the bound the certificate uses)."""
    p = preset("paper-example1")
    F, k = float(p.F), float(p.k)
    for kdt, bounded in ((0.5, True), (HOLD_KDT_MAX, True), (1.2, False), (1.9, False)):
        dt = kdt / k
        v, peak = F / k, 0.0
        for _ in range(400):
            v = (1 - k * dt) * v + dt * (-F * np.sign(v) if kdt > 1 else F)
            peak = max(peak, abs(v))
        assert (peak <= F / k * (1 + 1e-12)) == bounded, kdt


def test_shielded_tracking_at_the_bound_keeps_lemma_2_1(backend):
    """At control_dt = 1/k the package's own agent through the shield, with the ego's actions
    pushed around, stays within |v| <= F/k (it over-sped at 0.15 s before the bound)."""
    env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", shield=True,
                   control_dt=0.99 * float(max_control_dt(preset("paper-example1"))))
    obs, _ = env.reset(seed=0)
    agent, rng = TrackingAgent(), np.random.default_rng(0)
    w = env.unwrapped.world
    peak = 0.0
    for _ in range(1500):
        a, _ = agent.predict(obs)
        obs, _, term, trunc, info = env.step(np.clip(a + rng.uniform(-0.5, 0.5, 2), -1, 1))
        peak = max(peak, abs(w.state[0, 0, 3]))
        assert not term
    assert peak <= float(w.params.v_max[0]) * (1 + 1e-9)


@pytest.mark.parametrize("make", [
    lambda dt: gym.make("unicycle_env/Tracking-v0", shield=True, control_dt=dt),
    lambda dt: multi_v0.parallel_env(scenario="crossing", n_agents=3, control_dt=dt,
                                     shield=True),
    lambda dt: multi_v0.env(scenario="crossing", n_agents=3, control_dt=dt, shield="avoidance"),
    lambda dt: gym.make_vec("unicycle_env/Tracking-v0", num_envs=2, shield=True, control_dt=dt,
                            vectorization_mode="vector_entry_point"),
    lambda dt: World(make_scenario("paper-example1"), 2, control_dt=dt),
])
def test_shield_refuses_a_control_period_beyond_the_bound(make):
    with pytest.raises(ValueError, match=r"control_dt = 0\.15 s is beyond the shield's bound"):
        make(0.15)
    make(0.12)  # within 1/k = 0.1215 s


def test_unshielded_worlds_take_any_period_and_step_checks_switches():
    env = gym.make("unicycle_env/Tracking-v0", shield=False, control_dt=0.15)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    w = World(make_scenario("paper-example1"), 1, control_dt=0.15, shielded_agents=[False])
    w.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="beyond the shield's bound"):
        w.step(np.zeros((1, 1, 2)), np.random.default_rng(0), shielded=np.ones(1, bool))


def test_design_rejects_a_bad_control_period():
    with pytest.raises(ValueError, match="control_dt"):
        design(preset("paper-example1"), R=0.75, r_star=0.443, theta=0.04, eps=0.01, Delta=0.2,
               control_dt=-0.01)


# --- saturation -------------------------------------------------------------------------------

def test_shield_torque_requests_beyond_M_are_reported(backend):
    """Raw wheel torques, unshielded, push the speed beyond Lemma 2.1's bound; the shield,
    switched on there, then asks for more than M. The request is reported
    (``requested_torques``) and flagged (``saturated``); applied torques stay within ±M."""
    B = 64
    w = World(make_scenario("paper-example1"), B)
    rng = np.random.default_rng(0)
    w.reset(rng)
    g = np.random.default_rng(1)
    c, n, turn = g.uniform(0.0, 0.3, B), g.integers(1, 40, B), g.uniform(-0.05, 0.05, B)
    M = float(w.params.M[0])
    peak, flagged = 0.0, 0
    for t in range(1500):
        a = np.zeros((B, 1, 2))
        on = t < n
        a[:, 0, 0], a[:, 0, 1] = np.where(on, c - turn, 0), np.where(on, c + turn, 0)
        out = w.step(a, rng, torque=np.ones(1, bool), shielded=np.full(1, t >= 40))
        act = out["shield_active"][:, 0]
        ratio = np.abs(out["requested_torques"][:, 0]).max(-1) / M
        peak = max(peak, float((ratio * act).max()))
        over = act & (ratio > 1)
        flagged += int(over.sum())
        assert np.all(out["saturated"][:, 0][over])
        assert np.abs(out["torques"]).max() <= M
    assert peak > 1.0 and flagged > 0


def test_shielded_torque_actions_keep_lemma_2_1(backend):
    """With the shield on, raw torque actions are bounded to ‖u°‖ <= mu_bar even with nothing
    in range, so |v| <= F/k and |ω| <= tau_max/k hold (they did not: (1) has no friction, and
    the adversary used it to break the shield in crossing at 50 Hz)."""
    env = gym.make("unicycle_env/Tracking-v0", scenario="crossing", shield=True,
                   action_type="wheel_torque")
    env.reset(seed=0)
    w = env.unwrapped.world
    rng = np.random.default_rng(0)
    vmax, wmax = float(w.params.v_max[0]), float(w.params.omega_max[0])
    for t in range(1500):
        a = np.array([1.0, 1.0]) if t < 300 else rng.uniform(-1, 1, 2)
        _, _, term, _, info = env.step(a.astype(np.float32))
        x = w.state[0, 0]
        assert abs(x[3]) <= vmax * (1 + 1e-9) and abs(x[4]) <= wmax * (1 + 1e-9)
        assert not info["overspeed"]
        if term:
            break


def test_acceleration_actions_within_lemma_2_1_never_saturate(backend):
    env = gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=True)
    obs, _ = env.reset(seed=3)
    agent = TrackingAgent()
    for _ in range(1500):
        a, _ = agent.predict(obs)
        obs, _, term, trunc, info = env.step(a)
        assert not info["saturated"]
        if term:
            break


# --- composition rules ------------------------------------------------------------------------

def test_saturated_sum_warns_with_several_neighbours():
    with pytest.warns(UserWarning, match="unsafe when a vehicle senses several entities"):
        World(make_scenario("crossing", n_agents=3), 1, rule="saturated_sum")


@pytest.mark.filterwarnings("ignore:rule='saturated_sum' is unsafe:UserWarning")
def test_saturated_sum_fails_where_most_urgent_holds():
    """The measured failure the docs state: crossing N = 8, every vehicle on law (10)."""
    from unicycle_env.train.rollout import run_episodes

    res = {}
    for rule in ("saturated_sum", "most_urgent"):
        rows, _ = run_episodes(make_scenario("crossing", n_agents=8), TrackingAgent(),
                               shield=True, episodes=16, seed=0, batch=16, rule=rule)
        res[rule] = sum(r["violation"] for r in rows)
    assert res["saturated_sum"] > 0 and res["most_urgent"] == 0


# --- non-finite input -------------------------------------------------------------------------

def test_world_step_rejects_nan_actions_and_reports_nan_states(backend):
    w = World(make_scenario("clutter"), 2)
    rng = np.random.default_rng(0)
    w.reset(rng)
    a = np.zeros((2, w.N, 2))
    a[1, 0, 1] = np.nan
    with pytest.raises(ValueError, match="world 1, vehicle 0"):
        w.step(a, rng)
    w.state[0, 0, 3] = np.nan
    with pytest.raises(FloatingPointError, match="world 0, vehicle 0"):
        w.step(np.zeros((2, w.N, 2)), rng)


# --- review findings (adversarial pass on this first version) ---------------------------

def _pushed_env(kind):
    """An ego beyond Lemma 2.1's speeds (raw torques can get there), heading at an obstacle."""
    from unicycle_env.envs.shield import ShieldWrapper

    env = (gym.make("unicycle_env/Tracking-v0", shield=True, action_type="wheel_torque")
           if kind == "make" else
           ShieldWrapper(gym.make("unicycle_env/Tracking-v0", action_type="wheel_torque")))
    env.reset(seed=0)
    return env, push_beyond_lemma_2_1(env)


@pytest.mark.parametrize("kind", ["make", "wrapper"])
def test_a_request_beyond_M_is_reported_with_the_shield_made_or_wrapped(backend, kind):
    env, M = _pushed_env(kind)
    _, _, _, _, info = env.step(np.array([1.0, 1.0], dtype=np.float32))
    assert info["shield_active"] and info["saturated"]
    assert np.abs(info["requested_torques"]).max() > M >= np.abs(info["wheel_torques"]).max()


def test_saturated_is_false_for_requests_within_M(backend):
    """The round trip of a shield request through the action (≈1e-18 N m) is not saturation."""
    w = World(make_scenario("paper-example1"), 1)
    rng = np.random.default_rng(0)
    w.reset(rng)
    M, vmax = float(w.params.M[0]), float(w.params.v_max[0])
    active = 0
    for _ in range(3000):
        x = w.state[0, 0]
        err = (np.arctan2(-x[1], 1.665 - x[0]) - x[2] + np.pi) % (2 * np.pi) - np.pi
        turn = np.clip(3.0 * err - x[4], -1, 1)
        fwd = 1.0 if (abs(err) < 0.1 and x[3] < 0.9 * vmax) else (
            np.clip(-3 * x[3], -1, 1) if abs(err) >= 0.1 else 0.0)
        out = w.step(np.clip(np.array([[[fwd - turn, fwd + turn]]]) * 0.5, -1, 1), rng,
                     torque=np.ones(1, bool))
        active += int(out["shield_active"][0, 0])
        over = np.abs(out["requested_torques"][0, 0]).max() > M
        assert bool(out["saturated"][0, 0]) == over
        if out["overspeed"][0, 0] or out["contact"][0, 0]:
            break
    assert active > 100


def test_the_shield_filters_the_action_an_action_wrapper_hands_the_env():
    """ShieldWrapper over an action wrapper filters inside the env's own step, so it acts on
    the action the env receives (after the wrapper), exactly as gym.make(shield=True) fed the
    transformed action."""
    from gymnasium.wrappers import TransformAction

    from unicycle_env.envs.shield import ShieldWrapper
    from unicycle_env.train.bench import bench_scenario  # an obstacle always in range

    base = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario())
    flipped = ShieldWrapper(TransformAction(base, lambda a: -a, base.action_space))
    plain = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=True)
    rng = np.random.default_rng(0)
    flipped.reset(seed=1)
    plain.reset(seed=1)
    active = 0
    for _ in range(400):
        a = rng.uniform(-1, 1, 2).astype(np.float32)
        o1, _, t1, _, i1 = flipped.step(a)
        o2, _, t2, _, i2 = plain.step(-a)
        np.testing.assert_array_equal(o1, o2)
        active += bool(i1["shield_active"])
        if t1 or t2:
            break
    assert active > 0


def test_control_period_and_structure_are_fixed_after_construction():
    env = gym.make("unicycle_env/Tracking-v0", shield=True)
    w = env.unwrapped.world
    for name, value in (("dt", 0.2), ("substeps", 1), ("rule", "saturated_sum")):
        with pytest.raises(AttributeError, match="fixed at construction"):
            setattr(w, name, value)


def test_non_finite_entities_are_refused():
    from unicycle_env.scenarios import Obstacle
    from unicycle_env.trajectories import Circle

    with pytest.raises(ValueError, match="Obstacle.center must be two finite numbers"):
        Obstacle((float("nan"), 0.0))
    with pytest.raises(ValueError, match="Circle.phase must be finite"):
        Circle(1.0, 0.1, phase=float("nan"))


def test_world_step_checks_its_generator_and_flag_types():
    w = World(make_scenario("paper-example1"), 1)
    w.reset(np.random.default_rng(0))
    a = np.zeros((1, 1, 2))
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        w.step(a, None)
    with pytest.raises(TypeError, match="torque must be booleans"):
        w.step(a, np.random.default_rng(0), torque=np.array(["x"]))
    with pytest.raises(TypeError, match="shielded must be booleans"):
        w.step(a, np.random.default_rng(0), shielded=np.array([np.nan]))


def test_world_takes_a_scenario_name():
    assert World("crossing", 2).N == World(make_scenario("crossing"), 2).N

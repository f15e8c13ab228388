"""The envs' compiled lane equals their specification.

With the compiled step in use, the single and multi env read a step's rewards, terminations
and infos from the kernel's columns (:meth:`World.step_columns`,
:func:`unicycle_env.envs.common.column_infos`) and take the observations from the same
compiled call. The specification is the path through :meth:`World.step`'s dict and
``ObservationLayout.build``: switched on here by replacing ``World.columns_ok`` and
``ObservationLayout.compiled`` on the instances (compiled kernel, dict path: must be *equal*,
keys in order, types, dtypes, shapes and bits), and by the numpy backend (the numpy stages:
same keys and types, values to 1e-12). Every configuration of the measured step is covered:
shields (the paper's law, the CBF-QP, none, some agents), torque actions, sensing with every
error source, the nested info format, the ShieldWrappers (inside the step and around other
wrappers) and episodes that end.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401
from safety.shield import ShieldParallelWrapper, ShieldWrapper
from train.bench import bench_scenario
from unicycle_env import _accel, multi_v0

pytestmark = pytest.mark.skipif(not _accel.enabled(), reason="the compiled kernels are off")


def _noisy_crossing(n):
    import dataclasses as dc

    from unicycle_env.scenarios import make_scenario
    from unicycle_env.sensing import SensingModel

    tpl = make_scenario("crossing", n_agents=n).sample(np.random.default_rng(0))
    model = SensingModel(delay=0.13, noise_radius=0.03, noise_std=0.01, quantization=0.02,
                         dropout_prob=0.3, max_dropout_time=0.1)
    return dc.replace(tpl, agents=tuple(dc.replace(a, sensing=model) for a in tpl.agents))


def _spec_lane(env):
    """Send ``env``'s steps through World.step's dict and ObservationLayout.build."""
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    while hasattr(base, "env") and not hasattr(base, "world"):
        base = base.env
    base.world.columns_ok = lambda: False
    base.layout.compiled = lambda: False
    return env


def _same(a, b, exact: bool, where: str):
    assert type(a) is type(b), f"{where}: {type(a)} != {type(b)}"
    if isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} != {list(b)}"
        for k in a:
            _same(a[k], b[k], exact, f"{where}[{k!r}]")
        return
    if isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b), where
        if exact or a.dtype.kind == "b":
            np.testing.assert_array_equal(a, b, err_msg=where)
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=where)
        return
    if isinstance(a, float) and not exact:
        assert abs(a - b) <= 1e-12 or (np.isnan(a) and np.isnan(b)), where
        return
    assert a == b or (a != a and b != b), f"{where}: {a!r} != {b!r}"


SINGLE = {
    "bench (obstacle, delay, noise, law)": lambda: gym.make(
        "unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=True),
    "bench, cbf-qp, nested (driven at the obstacle)": lambda: gym.make(
        "unicycle_env/Tracking-v0", scenario=bench_scenario(), shield="cbf-qp",
        info_format="nested"),
    "noisy crossing, torques": lambda: gym.make(
        "unicycle_env/Tracking-v0", scenario=_noisy_crossing(4), shield=True,
        action_type="wheel_torque"),
    "clutter, no shield, torques, driven (episodes end)": lambda: gym.make(
        "unicycle_env/Tracking-v0", scenario="clutter", action_type="wheel_torque"),
    "bench, no shield, driven (episodes end)": lambda: gym.make(
        "unicycle_env/Tracking-v0", scenario=bench_scenario()),
    "ShieldWrapper inside": lambda: ShieldWrapper(gym.make(
        "unicycle_env/Tracking-v0", scenario=bench_scenario()).unwrapped),
    "ShieldWrapper around wrappers, torques": lambda: ShieldWrapper(gym.make(
        "unicycle_env/Tracking-v0", scenario=bench_scenario(), action_type="wheel_torque")),
}


def _roll_single(case, spec: bool, steps: int = 300):
    env = SINGLE[case]()
    if spec:
        _spec_lane(env)
    rng = np.random.default_rng(3)  # small actions (the shield acts), large ones (clipped)
    acts = (rng.uniform(-0.3, 0.3, (steps, 2)) * np.where(rng.random((steps, 1)) < 0.1, 5, 1)
            + (np.array([0.0, 0.8]) if "driven" in case else 0.0)).astype(np.float32)
    rows = [env.reset(seed=5)]
    ends = 0
    for a in acts:
        obs, reward, term, trunc, info = env.step(a)
        rows.append((obs, reward, term, trunc, info))
        if term or trunc:
            ends += 1
            rows.append(env.reset())
    return rows, ends


@pytest.mark.parametrize("case", list(SINGLE))
def test_single_env_lane_equals_the_dict_path_and_numpy(case, monkeypatch):
    fast, ends = _roll_single(case, spec=False)
    spec, _ = _roll_single(case, spec=True)
    for j, (a, b) in enumerate(zip(fast, spec, strict=True)):
        for x, y in zip(a, b, strict=True):
            _same(x, y, exact=True, where=f"{case}, row {j}")
    monkeypatch.setattr(_accel, "BACKEND", "numpy")
    slow, _ = _roll_single(case, spec=False)
    for j, (a, b) in enumerate(zip(fast, slow, strict=True)):
        for x, y in zip(a, b, strict=True):
            _same(x, y, exact=False, where=f"{case} (numpy), row {j}")
    acted = sum(bool(np.asarray(r[4].get("shield_active", r[4].get("shield", {}).get(
        "active", False)))) for r in fast if len(r) == 5)
    if "no shield" not in case:
        assert acted > 0, "the shield never acted: the comparison would not cover it"
    if "episodes end" in case:
        assert ends > 0
    if case.startswith("bench, no shield"):  # ended by contact: every reward term covered
        assert any(r[4]["reward_contact"] < 0 for r in fast if len(r) == 5)


MULTI = {
    "crossing 3, law": lambda: multi_v0.parallel_env(scenario="crossing", n_agents=3,
                                                     shield=True),
    "noisy crossing 4, cbf-qp, torques, nested": lambda: multi_v0.parallel_env(
        scenario=_noisy_crossing(4), shield="cbf-qp", action_type="wheel_torque",
        info_format="nested"),
    "crossing 3, one agent shielded": lambda: multi_v0.parallel_env(
        scenario="crossing", n_agents=3, shield=True, shielded_agents={"robot_1"}),
    "crossing 3, ShieldParallelWrapper": lambda: ShieldParallelWrapper(
        multi_v0.parallel_env(scenario="crossing", n_agents=3, max_cycles=60)),
}


def _roll_multi(make, spec: bool, steps: int = 150):
    env = make()
    if spec:
        _spec_lane(env)
    rows = [env.reset(seed=5)]
    names = list(env.possible_agents)
    acts = np.random.default_rng(3).uniform(-1.3, 1.3, (steps, len(names), 2)).astype(
        np.float32)
    for a in acts:
        if not env.agents:
            rows.append(env.reset())
        rows.append(env.step({n: a[i] for i, n in enumerate(names)}))
    return rows


@pytest.mark.parametrize("case", list(MULTI))
def test_multi_env_lane_equals_the_dict_path_and_numpy(case, monkeypatch):
    fast = _roll_multi(MULTI[case], spec=False)
    spec = _roll_multi(MULTI[case], spec=True)
    for j, (a, b) in enumerate(zip(fast, spec, strict=True)):
        for x, y in zip(a, b, strict=True):
            _same(x, y, exact=True, where=f"{case}, row {j}")
    monkeypatch.setattr(_accel, "BACKEND", "numpy")
    slow = _roll_multi(MULTI[case], spec=False)
    for j, (a, b) in enumerate(zip(fast, slow, strict=True)):
        for x, y in zip(a, b, strict=True):
            _same(x, y, exact=False, where=f"{case} (numpy), row {j}")


def test_the_lane_follows_a_new_filter_and_a_patched_step():
    """set_filter after steps remakes the switches; a World.step replaced on the instance is
    called (the lane never bypasses a user's step)."""
    env = gym.make("unicycle_env/Tracking-v0", scenario="crossing", shield=True)
    env.reset(seed=0)
    w = env.unwrapped.world
    env.step(np.zeros(2, np.float32))
    w.set_filter("cbf-qp")
    info = env.step(np.zeros(2, np.float32))[4]
    assert "shield_slack" in info and "shield_V" not in info
    calls = []
    plain = w.step

    def spy(*args, **kwargs):
        calls.append(1)
        return plain(*args, **kwargs)

    w.step = spy
    env.step(np.zeros(2, np.float32))
    assert calls == [1]


def test_a_changed_torque_mask_and_cooperating_take_effect():
    """The switches are made once per torque mask: a torque mask reassigned or edited in
    place acts at the next step, as it did before the lane (a reviewer's finding); the
    world's cooperating flags are assigned as a whole (read-only, checked)."""
    env = gym.make("unicycle_env/Tracking-v0", scenario="crossing").unwrapped
    env.reset(seed=0)
    a = np.float32([0.5, 0.5])
    env.step(a)
    env.torque_mask = np.array([True, False, False, False])
    M = float(np.atleast_1d(env.world.params.M)[0])
    np.testing.assert_allclose(env.step(a)[4]["wheel_torques"], 0.5 * M)
    env.torque_mask[0] = False
    assert not np.allclose(env.step(a)[4]["wheel_torques"], 0.5 * M)
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3)
    par.reset(seed=0)
    par.step({n: a for n in par.agents})
    par.torque_mask = np.ones(3, bool)
    np.testing.assert_allclose(par.step({n: a for n in par.agents})[4]["robot_1"][
        "wheel_torques"], 0.5 * M)
    with pytest.raises(ValueError, match="read-only"):
        par.world.cooperating[0] = True
    with pytest.raises(ValueError, match="cooperating must be 3 booleans"):
        par.world.cooperating = np.zeros(2, bool)


def test_a_copied_worlds_cooperating_edit_acts_on_both_paths(monkeypatch):
    """A deep copy's cooperating array is writeable again; an edit in place acts in the
    compiled step as in numpy (a reviewer's finding: a stale cached flag)."""
    import copy

    from unicycle_env.world import World

    def roll(backend):
        monkeypatch.setattr(_accel, "BACKEND", backend)
        w = World("crossing", 1, shield="cbf-qp", shielded_agents=[0])
        w.reset(np.random.default_rng(0))
        w = copy.deepcopy(w)
        w.cooperating[1:] = True
        rng = np.random.default_rng(1)
        return np.array([w.step(w.tracking_actions(), rng)["u"][0, 0] for _ in range(300)])

    np.testing.assert_allclose(roll("auto"), roll("numpy"), rtol=0, atol=1e-12)


def test_replaced_methods_the_lane_stands_for_are_called():
    """A World subclass's _check_state runs at every compiled step; a step_columns replaced
    on the instance is what the env calls; a MultiTrackingEnv subclass whose
    validate_actions predates clip= still steps (reviewers' findings)."""
    from unicycle_env.envs.multi import MultiTrackingEnv
    from unicycle_env.world import World

    class Checked(World):
        calls = 0

        def _check_state(self):
            Checked.calls += 1
            super()._check_state()

    w = Checked("crossing", 1)
    w.reset(np.random.default_rng(0))
    for _ in range(5):
        w.step(np.zeros((1, 4, 2)), np.random.default_rng(1))
    assert Checked.calls == 5
    env = gym.make("unicycle_env/Tracking-v0", scenario="crossing").unwrapped
    env.reset(seed=0)
    calls, plain = [], env.world.step_columns
    env.world.step_columns = lambda *a, **k: (calls.append(1), plain(*a, **k))[1]
    env.step(np.zeros(2, np.float32))
    assert calls == [1]

    class Mine(MultiTrackingEnv):
        def validate_actions(self, actions):
            return super().validate_actions(actions)

    par = Mine(scenario="crossing", n_agents=3)
    par.reset(seed=0)
    par.step({n: np.zeros(2, np.float32) for n in par.agents})


def test_step_columns_refuses_what_the_kernel_cannot_read():
    """The kernel does no bounds checks: step_columns refuses a wrong shape, dtype or layout
    (a reviewer read memory past a (1, 1, 2) action)."""
    from unicycle_env.world import World

    w = World("crossing", 2)
    w.reset(np.random.default_rng(0))
    flags = w.step_flags()
    rng = np.random.default_rng(0)
    for bad in (np.zeros((1, 4, 2)), np.zeros((2, 4, 3)), np.zeros((2, 4, 2), np.float32),
                np.zeros((2, 4, 2, 2))[..., 0], np.zeros((2, 4, 2)).tolist()):
        with pytest.raises(ValueError, match="C-contiguous float64 array of shape"):
            w.step_columns(bad, rng, flags)
    assert w.step_columns(np.zeros((2, 4, 2)), rng, flags) is not None


def test_a_deep_copy_keeps_aliases_and_copies_object_arrays():
    import copy

    env = gym.make("unicycle_env/Tracking-v0", scenario="crossing")
    env.reset(seed=0)
    info = env.step(np.zeros(2, np.float32))[4]
    info["events"] = np.empty(1, dtype=object)
    info["events"][0] = [1]
    info["alias"] = info["wheel_torques"]
    dup = copy.deepcopy(info)
    dup["events"][0].append(2)
    assert info["events"][0] == [1]
    assert dup["alias"] is dup["wheel_torques"] and dup["alias"] is not info["alias"]


def test_small_validation_corners():
    """A finite longdouble beyond float64 is clipped, not called non-finite; a shield switch
    of floats is refused even after a bool one was used (reviewers' findings)."""
    from unicycle_env.actions import check_action

    big = np.array([1e300, 0.0], dtype=np.longdouble) * np.longdouble(1e100)
    if np.isfinite(big).all():  # a platform whose longdouble is wider than float64
        np.testing.assert_array_equal(check_action(big, (2,)), [1.0, 0.0])
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True)
    par.reset(seed=0)
    acts = {n: np.zeros(2) for n in par.agents}
    par.shielded_step(acts, np.array([True, False, True]))
    with pytest.raises(TypeError, match="booleans"):
        par.shielded_step(dict(acts), np.array([1.0, 0.0, 1.0]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_call_draws_equal_the_uniform_angles(seed):
    """World._draws takes the disc noise's radii and angles from one ``rng.random`` call:
    the angles equal ``rng.uniform(-pi, pi)`` bit for bit, and the stream goes on alike."""
    from unicycle_env.world import World

    w = World(_noisy_crossing(4), 3)
    shape = (3, w.N, w.E)
    a, b = np.random.default_rng(seed), np.random.default_rng(seed)
    u, ang, gauss, drop = w._draws(a, 3)
    want_u, want_ang = b.random(shape), b.uniform(-np.pi, np.pi, shape)
    np.testing.assert_array_equal(u, want_u)
    np.testing.assert_array_equal(ang, want_ang)
    np.testing.assert_array_equal(gauss, b.standard_normal(shape + (2,)))
    np.testing.assert_array_equal(drop, b.random(shape))
    assert a.random() == b.random()
    big = np.random.default_rng(seed).random(10**6)
    np.testing.assert_array_equal(-np.pi + (2.0 * np.pi) * big,
                                  np.random.default_rng(seed).uniform(-np.pi, np.pi, 10**6))


@pytest.mark.parametrize("info_format", ["flat", "nested"])
def test_a_deep_copy_of_an_info_is_equal_and_independent(info_format):
    """StepInfo's deep copy (what SB3's DummyVecEnv takes of every info at every step) equals
    the info, shares no array with it, and a change of the copy leaves the info alone."""
    import copy
    import pickle

    from unicycle_env.envs.common import StepInfo

    env = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=True,
                   info_format=info_format)
    env.reset(seed=0)
    info = env.step(np.float32([0.1, 0.2]))[4]
    assert type(info) is StepInfo and isinstance(info, dict)
    dup = copy.deepcopy(info)
    _same(dup, info, exact=True, where="deepcopy")

    def arrays(d):
        for v in d.values():
            if isinstance(v, dict):
                yield from arrays(v)
            elif isinstance(v, np.ndarray):
                yield v

    originals = [a.copy() for a in arrays(info)]
    for a, b in zip(arrays(dup), arrays(info), strict=True):
        assert not np.shares_memory(a, b)
        a[...] = ~a if a.dtype == bool else a + 1.0
    for a, want in zip(arrays(info), originals, strict=True):
        np.testing.assert_array_equal(a, want)
    _same(pickle.loads(pickle.dumps(info)), info, exact=True, where="pickle")


@pytest.mark.parametrize("B", [2, _accel.PARALLEL_MIN_WORLDS])
def test_the_kernel_reports_a_non_finite_state(B):
    """The kernel counts the vehicles whose state is no longer finite (serial and parallel);
    the step raises FloatingPointError naming the first, in the world step and in the envs'
    lane alike."""
    from unicycle_env.world import World

    w = World("clutter", B)
    rng = np.random.default_rng(0)
    w.reset(rng)
    w.state[B - 1, 0, 4] = np.inf
    with pytest.raises(FloatingPointError, match=f"world {B - 1}, vehicle 0"):
        w.step(np.zeros((B, w.N, 2)), rng)
    env = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=True)
    env.reset(seed=0)
    env.unwrapped.world.state[0, 0, 3] = np.nan
    with pytest.raises(FloatingPointError, match="world 0, vehicle 0"):
        env.step(np.zeros(2, np.float32))


@pytest.mark.parametrize("where", ["class", "instance"])
@pytest.mark.parametrize("kind", ["single", "multi"])
def test_a_replaced_observation_build_is_called_by_the_step(where, kind, monkeypatch):
    """The lane builds the observations in the kernel only when ObservationLayout.build is
    this module's: a patch of the class or of the instance is what reset and step return
    (a reviewer found the step bypassing both)."""
    from unicycle_env.observations import ObservationLayout

    plain = ObservationLayout.build

    def marked(self):
        obs = plain(self)
        obs[..., 0] = 0.125  # inside the box (the env checker would warn)
        return obs

    if kind == "single":
        env = gym.make("unicycle_env/Tracking-v0", scenario=bench_scenario(), shield=True)
        layout = env.unwrapped.layout
    else:
        env = multi_v0.parallel_env(scenario="crossing", n_agents=3, shield=True)
        layout = env.layout
    if where == "class":
        monkeypatch.setattr(ObservationLayout, "build", marked)
    else:
        layout.build = marked.__get__(layout)
    obs = env.reset(seed=0)[0]
    first = obs[0] if kind == "single" else obs["robot_0"][0]
    step = env.step(np.zeros(2, np.float32) if kind == "single"
                    else {a: np.zeros(2, np.float32) for a in env.possible_agents})[0]
    after = step[0] if kind == "single" else step["robot_1"][0]
    assert first == after == 0.125


def test_check_env_passes_on_a_shield_wrapper_and_its_spec_remakes_it():
    """ShieldWrapper records its arguments: Gymnasium's check_env (which remakes the env from
    its spec) passes, and env.spec.make() gives the same wrapper (a reviewer's finding)."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    env = ShieldWrapper(gym.make("unicycle_env/Tracking-v0", scenario="clutter"), "avoidance")
    with warnings.catch_warnings():  # check_env's note that the env is wrapped (it is)
        warnings.filterwarnings("ignore", message=".*different from the unwrapped")
        check_env(env, skip_render_check=False)
    again = env.spec.make()
    assert isinstance(again, ShieldWrapper)
    a = np.float32([0.3, -0.2])
    env.reset(seed=1)
    again.reset(seed=1)
    _same(env.step(a)[4], again.step(a)[4], exact=True, where="remade")

"""Flat infos: one number or fixed-size numeric array per key, the same keys at reset and at
every step, in every env and on every shield path; ``info_format="nested"`` is the same content
grouped (``unicycle_env.world.columns.nest_info``).

Covered: the single env (no shield, the paper's law, the CBF-QP filter; acceleration and
wheel-torque actions), the PettingZoo env (parallel and AEC), the native vector env (its three
autoreset modes, against Gymnasium's ``SyncVectorEnv`` of single envs) and the wrappers of
:mod:`unicycle_env.envs.shield` (``ShieldWrapper`` over other wrappers or a subclass with its own
``step``, ``ShieldParallelWrapper`` over the env or a subclass).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import unicycle_env  # noqa: F401  (registers the ids)
from tests.helpers import push_beyond_lemma_2_1
from unicycle_env import multi_v0
from unicycle_env.agents.tracking import TrackingAgent
from unicycle_env.envs.common import NESTED, nest_info
from unicycle_env.envs.multi import MultiTrackingEnv
from unicycle_env.envs.shield import ShieldParallelWrapper, ShieldWrapper
from unicycle_env.envs.single import TrackingEnv

pytestmark = pytest.mark.e2e  # every env through the field's clients (TorchRL, PettingZoo)

TRACKING = "unicycle_env/Tracking-v0"
SCALARS = (bool, int, float)  # or numpy scalars: numbers with a dtype
# the keys every env reports besides the shield's and the reward terms'
BASE_KEYS = {"time", "cost", "min_distance", "tracking_error", "wheel_torques",
             "requested_torques", "saturated", "contact", "overspeed", "out_of_arena",
             "uncertified"}
SHIELD_KEYS = {"shield_active", "shield_u", "shield_u_nominal", "shield_intervention",
               "shield_nearest_estimate"}
REWARD_KEYS = {"reward_tracking", "reward_effort", "reward_safety", "reward_contact"}
VECTORS = {"wheel_torques", "requested_torques", "shield_u", "shield_u_nominal"}  # (2,) each
# paper-example2: two vehicles meet head-on; every filter acts within LENGTH steps
SCENARIO, LENGTH = "paper-example2", 160
DIAGNOSTICS = {False: {"shield_V"}, True: {"shield_V"},  # the world's law also without a shield
               "cbf-qp": {"shield_infeasible", "shield_slack"}}


# --- checks ----------------------------------------------------------------------------------

def _signature(info: dict) -> dict:
    """``{key: (dtype kind, shape)}`` of a flat info, asserting every value is a number (a
    Python bool, int or float, or a numpy scalar) or a numeric numpy array."""
    sig = {}
    for key, value in info.items():
        assert isinstance(key, str), key
        ok = type(value) in SCALARS or isinstance(value, (np.ndarray, np.generic))
        assert ok, f"{key}: {type(value).__name__} {value!r}"
        arr = np.asarray(value)
        assert arr.dtype.kind in "biuf", f"{key}: dtype {arr.dtype}"
        sig[key] = (arr.dtype.kind, arr.shape)
    return sig


def _check_flat(info: dict, diagnostics=("shield_V",)) -> dict:
    """The signature of a flat single- or multi-agent info, with its expected keys and shapes."""
    sig = _signature(info)
    assert set(sig) == BASE_KEYS | SHIELD_KEYS | REWARD_KEYS | set(diagnostics), sorted(sig)
    for key in VECTORS:
        assert sig[key] == ("f", (2,)), (key, sig[key])
    flags = {"saturated", "contact", "overspeed", "out_of_arena", "uncertified", "shield_active"}
    for key in flags:
        assert sig[key] == ("b", ()), (key, sig[key])
    for key in set(sig) - VECTORS - flags:
        assert sig[key] == ("f", ()), (key, sig[key])
    return sig


def _same(a, b, where=""):
    """``a`` equals ``b``: nested dicts key by key, arrays with numpy (inf equals inf)."""
    if isinstance(a, dict) or isinstance(b, dict):
        assert isinstance(a, dict) and isinstance(b, dict), where
        assert set(a) == set(b), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            _same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
        assert np.asarray(a).dtype == np.asarray(b).dtype, where
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def _check_nested(flat: dict, nested: dict, where=""):
    """``nested`` is the nested form of ``flat``: grouped under ``shield`` and
    ``reward_terms``, equal in content."""
    assert set(NESTED.values()) <= set(nested), f"{where}: {sorted(nested)}"
    assert not any(k.startswith(("shield_", "reward_")) for k in set(nested) - set(
        NESTED.values())), sorted(nested)
    assert all(isinstance(nested[g], dict) for g in NESTED.values())
    assert {f"reward_{k}" for k in nested["reward_terms"]} == REWARD_KEYS
    _same(nest_info(flat), nested, where)


# --- the single env ---------------------------------------------------------------------------

def _agent(env, action_type):
    params = env.unwrapped.world.params[0] if action_type == "wheel_torque" else None
    return TrackingAgent(action_type, params=params)


@pytest.mark.parametrize("action_type", ["acceleration", "wheel_torque"])
@pytest.mark.parametrize("shield", [False, True, "cbf-qp"])
def test_single_env_infos_are_flat_with_the_reset_keys(shield, action_type):
    kw = dict(scenario=SCENARIO, shield=shield, action_type=action_type)
    flat = gym.make(TRACKING, max_episode_steps=LENGTH, **kw)
    nested = gym.make(TRACKING, max_episode_steps=LENGTH, info_format="nested", **kw)
    assert flat.unwrapped.info_format == "flat" and nested.unwrapped.info_format == "nested"
    agent = _agent(flat, action_type)
    obs, info = flat.reset(seed=3)
    obs_n, info_n = nested.reset(seed=3)
    reset = _check_flat(info, DIAGNOSTICS[shield])
    _check_nested(info, info_n, "reset")
    # at reset: the measured start, no input, nothing active, every reward term 0
    assert info["time"] == 0.0 and not info["shield_active"] and not info["saturated"]
    assert all(info[k] == 0.0 for k in REWARD_KEYS)
    for key in VECTORS:
        np.testing.assert_array_equal(info[key], 0.0)
    assert info["tracking_error"] == pytest.approx(float(np.linalg.norm(obs[:2])), rel=1e-6)
    steps = active = 0
    while True:
        action = agent.predict(obs)[0]
        obs, reward, term, trunc, info = flat.step(action)
        obs_n, reward_n, term_n, trunc_n, info_n = nested.step(action)
        steps += 1
        assert _check_flat(info, DIAGNOSTICS[shield]) == reset, f"step {steps}"
        _check_nested(info, info_n, f"step {steps}")
        np.testing.assert_array_equal(obs, obs_n)
        assert reward == reward_n == pytest.approx(sum(info[k] for k in REWARD_KEYS))
        assert info["time"] == pytest.approx(steps * flat.unwrapped.world.dt)
        active += info["shield_active"]
        if term or trunc:
            break
    assert steps == LENGTH and term is False  # the time limit, the episode ran
    assert (active > 0) == bool(shield)  # the filter acted (so its keys carried values)


def test_single_env_infos_are_flat_after_a_termination():
    """The step that terminates (here: over-speed under raw torques) has the reset's keys."""
    env = gym.make(TRACKING, scenario="circle", action_type="wheel_torque")
    _, info = env.reset(seed=0)
    reset = _check_flat(info, ())  # no filter anywhere (no scripted vehicle): no diagnostic
    for _ in range(2000):
        _, _, term, trunc, info = env.step(np.ones(2, dtype=np.float32))
        assert _check_flat(info, ()) == reset
        if term or trunc:
            break
    assert term and (info["overspeed"] or info["out_of_arena"] or info["contact"])


@pytest.mark.parametrize("value", ["bogus", "Flat", None, 1])
def test_a_wrong_info_format_raises_naming_it(value):
    with pytest.raises(ValueError, match="info_format"):
        gym.make(TRACKING, info_format=value)
    with pytest.raises(ValueError, match="info_format"):
        TrackingEnv(info_format=value)
    with pytest.raises(ValueError, match="info_format"):
        multi_v0.parallel_env(scenario="crossing", info_format=value)
    with pytest.raises(ValueError, match="info_format"):
        multi_v0.env(scenario="crossing", info_format=value)


# --- the PettingZoo env -----------------------------------------------------------------------

MULTI = dict(scenario=SCENARIO, max_steps=LENGTH)


@pytest.mark.parametrize("shield,shielded_agents", [(False, None), (True, None),
                                                     (True, {"robot_1"}), ("cbf-qp", None)])
def test_parallel_env_infos_are_flat_with_the_reset_keys(shield, shielded_agents):
    kw = dict(MULTI, shield=shield, shielded_agents=shielded_agents)
    flat = multi_v0.parallel_env(**kw)
    nested = multi_v0.parallel_env(info_format="nested", **kw)
    diag = set() if shield is False else DIAGNOSTICS[shield]  # no filter in the world
    obs, infos = flat.reset(seed=1)
    _, infos_n = nested.reset(seed=1)
    assert set(infos) == set(flat.possible_agents)
    reset = {a: _check_flat(infos[a], diag) for a in infos}
    for a in infos:
        _check_nested(infos[a], infos_n[a], f"reset, {a}")
    agent, steps, active = TrackingAgent(), 0, dict.fromkeys(flat.possible_agents, 0)
    while flat.agents:
        acts, _ = agent.predict(obs)
        obs, rewards, terms, truncs, infos = flat.step(acts)
        _, rewards_n, _, _, infos_n = nested.step(acts)
        steps += 1
        assert set(infos) == set(reset)
        for a in infos:
            assert _check_flat(infos[a], diag) == reset[a], f"step {steps}, {a}"
            _check_nested(infos[a], infos_n[a], f"step {steps}, {a}")
            assert rewards[a] == rewards_n[a]
            active[a] += infos[a]["shield_active"]
    assert steps == MULTI["max_steps"] and not nested.agents
    on = set(flat.possible_agents if shield and shielded_agents is None
             else shielded_agents or ())
    assert all(active[a] == 0 for a in set(active) - on)
    if shield:
        assert any(active[a] > 0 for a in on)


@pytest.mark.parametrize("shield", [False, True])
def test_aec_env_infos_are_flat_with_the_reset_keys(shield):
    flat = multi_v0.env(**MULTI, shield=shield)
    nested = multi_v0.env(**MULTI, shield=shield, info_format="nested")
    diag = DIAGNOSTICS[shield] if shield else set()
    flat.reset(seed=2)
    nested.reset(seed=2)
    reset = {a: _check_flat(flat.infos[a], diag) for a in flat.agents}
    for a in flat.agents:
        _check_nested(flat.infos[a], nested.infos[a], f"reset, {a}")
    turns = 0
    for a in flat.agent_iter():
        obs, reward, term, trunc, info = flat.last()
        assert nested.agent_selection == a
        _, reward_n, _, _, info_n = nested.last()
        assert _check_flat(info, diag) == reset[a], f"turn {turns}, {a}"
        _check_nested(info, info_n, f"turn {turns}, {a}")
        assert reward == reward_n
        action = None if term or trunc else flat.unwrapped.world.tracking_actions()[
            0, flat.possible_agents.index(a)]
        flat.step(action)
        nested.step(action)
        turns += 1
    assert turns == len(reset) * (MULTI["max_steps"] + 1)  # every step, then the last turns


# --- the native vector env --------------------------------------------------------------------

N_ENVS, LIMIT, STEPS = 3, 30, 75


def _vector_actions(k, rng):
    """Small random torques, sub-env 1 at full torque for a while: it ends (over-speed) before
    the others reach the time limit, so the sub-envs autoreset out of step."""
    a = rng.uniform(-0.2, 0.2, (N_ENVS, 2))
    if 2 <= k < 20:
        a[1] = 1.0
    return a


def _check_vector(infos: dict, where: str, keys: set) -> None:
    """Vector infos: ``keys`` (and their masks), ``(num_envs,)`` or ``(num_envs, 2)`` numeric
    arrays, ``(num_envs,)`` bool masks."""
    data = {k for k in infos if not k.startswith("_")} - {"final_obs", "final_info"}
    assert data == keys, f"{where}: {sorted(data ^ keys)}"
    for key in data:
        val, mask = infos[key], infos[f"_{key}"]
        assert isinstance(val, np.ndarray) and val.dtype.kind in "biuf", (where, key)
        assert val.shape == ((N_ENVS, 2) if key in VECTORS else (N_ENVS,)), (where, key)
        assert mask.dtype == np.bool_ and mask.shape == (N_ENVS,), (where, key)
        assert not np.any(val[~mask]), f"{where}: {key} nonzero where masked out"


def _same_vector(native: dict, sync: dict, where: str) -> None:
    """The native vector env's infos equal those ``SyncVectorEnv`` builds from single envs:
    keys, masks, dtypes and values (to 1e-12), ``final_info`` too."""
    assert set(native) == set(sync), f"{where}: {sorted(set(native) ^ set(sync))}"
    for key, want in sync.items():
        got = native[key]
        if key == "final_info":
            _same_vector(got, want, f"{where}, final_info")
        elif key == "final_obs":
            for g, w in zip(got, want, strict=True):
                assert (g is None) == (w is None), where
                if w is not None:
                    np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12, err_msg=where)
        else:
            assert got.dtype == want.dtype and got.shape == want.shape, (
                f"{where}: {key} {got.dtype}{got.shape} != {want.dtype}{want.shape}")
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12,
                                       err_msg=f"{where}: {key}")


@pytest.mark.parametrize("mode", list(AutoresetMode))
@pytest.mark.parametrize("shield", [False, True])
def test_vector_env_infos_are_flat_and_those_of_sync_vector_env(mode, shield):
    kw = dict(scenario="paper-example1", shield=shield, action_type="wheel_torque")
    native = gym.make_vec(TRACKING, num_envs=N_ENVS, vectorization_mode="vector_entry_point",
                          max_episode_steps=LIMIT, autoreset_mode=mode, **kw)
    sync = SyncVectorEnv([lambda: gym.make(TRACKING, max_episode_steps=LIMIT, **kw)] * N_ENVS,
                         autoreset_mode=mode)
    single_reset = gym.make(TRACKING, **kw).reset(seed=0)[1]
    keys = set(single_reset)  # the single env's flat keys
    # paper-example1 has one vehicle: without a shield no filter runs, so no diagnostic
    assert keys == BASE_KEYS | SHIELD_KEYS | REWARD_KEYS | (DIAGNOSTICS[shield] if shield
                                                           else set())
    obs, infos = native.reset(seed=5)
    obs_s, infos_s = sync.reset(seed=5)
    _check_vector(infos, "reset", keys)
    assert all(infos[f"_{k}"].all() for k in keys)
    _same_vector(infos, infos_s, "reset")
    rng = np.random.default_rng(0)
    seen = {"ended": 0, "out_of_step": 0, "final_info": 0}
    for k in range(STEPS):
        actions = _vector_actions(k, rng)
        obs, _, term, trunc, infos = native.step(actions)
        obs_s, _, term_s, trunc_s, infos_s = sync.step(actions)
        where = f"{mode.name}, shield={shield}: step {k}"
        np.testing.assert_allclose(obs, obs_s, rtol=1e-12, atol=1e-12, err_msg=where)
        np.testing.assert_array_equal(term, term_s)
        np.testing.assert_array_equal(trunc, trunc_s)
        _check_vector(infos, where, keys)
        assert all(infos[f"_{key}"].all() for key in keys), where  # every sub-env reports
        _same_vector(infos, infos_s, where)
        ended = term | trunc
        if mode == AutoresetMode.SAME_STEP and ended.any():
            seen["final_info"] += 1
            _check_vector(infos["final_info"], f"{where}, final_info", keys)
            for key in keys:
                np.testing.assert_array_equal(infos["final_info"][f"_{key}"], ended)
            # the reset sub-envs report their new episode's start
            assert np.all(infos["time"][ended] == 0.0), where
        if mode == AutoresetMode.DISABLED and ended.any():
            obs, infos = native.reset(options={"reset_mask": ended})
            obs_s, infos_s = sync.reset(options={"reset_mask": ended})
            _check_vector(infos, f"{where}, reset_mask", keys)
            for key in keys:
                np.testing.assert_array_equal(infos[f"_{key}"], ended)
            _same_vector(infos, infos_s, f"{where}, reset_mask")
        seen["ended"] += int(ended.sum())
        seen["out_of_step"] += bool(ended.any() and not ended.all())
    assert seen["ended"] >= N_ENVS + 1
    assert seen["out_of_step"] >= (0 if shield else 1)  # over-speed needs an unshielded push
    assert (seen["final_info"] > 0) == (mode == AutoresetMode.SAME_STEP)


def test_sync_vector_env_batches_the_single_env_infos_as_numeric_arrays():
    sync = SyncVectorEnv([lambda: gym.make(TRACKING, scenario=SCENARIO)] * 2)
    _, infos = sync.reset(seed=0)
    *_, step = sync.step(np.zeros((2, 2)))
    for where, batch in (("reset", infos), ("step", step)):
        odd = sorted(k for k, v in batch.items() if v.dtype.kind not in "biuf")
        assert not odd, f"{where}: non-numeric arrays {odd}"


def test_same_step_autoreset_gives_the_final_info_mask():
    kw = dict(scenario=SCENARIO, max_episode_steps=3, autoreset_mode=AutoresetMode.SAME_STEP)
    native = gym.make_vec(TRACKING, num_envs=2, vectorization_mode="vector_entry_point", **kw)
    native.reset(seed=0)
    for _ in range(3):
        *_, trunc, infos = native.step(np.zeros((2, 2)))
    assert trunc.all() and "final_info" in infos
    np.testing.assert_array_equal(infos["_final_info"], trunc)


def test_vector_env_next_step_autoreset_reports_the_reset_infos():
    """NEXT_STEP: the autoreset step reports the restarted sub-envs' reset infos, masked in."""
    env = gym.make_vec(TRACKING, num_envs=N_ENVS, vectorization_mode="vector_entry_point",
                       scenario="paper-example1", max_episode_steps=4)
    _, start = env.reset(seed=0)
    a = np.zeros((N_ENVS, 2))
    for _ in range(4):
        *_, trunc, infos = env.step(a)
    assert trunc.all() and np.all(infos["time"] > 0)
    _, reward, term, trunc, infos = env.step(a)  # the autoreset step
    assert not (term | trunc).any() and np.all(reward == 0)
    _same_vector(infos, start, "autoreset step")  # paper-example1 starts where it started


@pytest.mark.parametrize("agents", ["ego", "all"])
def test_vector_env_infos_of_every_learner(agents):
    env = gym.make_vec(TRACKING, num_envs=2, vectorization_mode="vector_entry_point",
                       scenario="crossing", agents=agents, shield=True)
    n = env.num_envs
    _, infos = env.reset(seed=0)
    keys = {k for k in infos if not k.startswith("_")}
    assert keys == BASE_KEYS | SHIELD_KEYS | REWARD_KEYS | {"shield_V"}
    for _ in range(5):
        *_, step_infos = env.step(np.zeros((n, 2)))
        assert {k for k in step_infos if not k.startswith("_")} == keys
        for key in keys:
            assert step_infos[key].shape == ((n, 2) if key in VECTORS else (n,))
            assert step_infos[key].dtype == infos[key].dtype, key


# --- the wrappers over other wrappers and over subclasses --------------------------------------

class OwnStep(TrackingEnv):
    """A subclass with its own ``step``: ShieldWrapper shields inside it all the same."""

    def step(self, action):
        return super().step(action)


def _over_wrappers(info_format):
    base = gym.make(TRACKING, scenario=SCENARIO, info_format=info_format)
    return gym.wrappers.TransformObservation(base, lambda o: o, base.observation_space)


def _own_step(info_format):
    return OwnStep(scenario=SCENARIO, info_format=info_format)


@pytest.mark.parametrize("make", [_over_wrappers, _own_step], ids=["wrappers", "own-step"])
@pytest.mark.parametrize("shield", ["avoidance", "cbf-qp"])
def test_shield_wrapper_writes_flat_or_nested_keys(make, shield):
    flat = ShieldWrapper(make("flat"), shield)
    nested = ShieldWrapper(make("nested"), shield)
    assert flat.unwrapped.shielded and nested.unwrapped.shielded  # inside the env's step
    diag = DIAGNOSTICS[True if shield == "avoidance" else shield]
    agent = TrackingAgent()
    obs, info = flat.reset(seed=0)
    _, info_n = nested.reset(seed=0)
    reset = _check_flat(info, diag)
    _check_nested(info, info_n, "reset")
    active = 0
    for k in range(LENGTH):
        action = agent.predict(obs)[0]
        obs, _, term, trunc, info = flat.step(action)
        _, _, _, _, info_n = nested.step(action)
        assert _check_flat(info, diag) == reset, f"step {k}"
        _check_nested(info, info_n, f"step {k}")
        active += info["shield_active"]
        if term or trunc:
            break
    assert active > 0  # the wrapper's filter acted and wrote its keys


def test_shield_wrapper_reports_a_request_beyond_M_in_both_formats():
    """A saturated shield's request is the env's own top-level key in either format."""
    out = {}
    for fmt in ("flat", "nested"):
        env = ShieldWrapper(gym.make(TRACKING, action_type="wheel_torque", info_format=fmt))
        env.reset(seed=0)
        M = push_beyond_lemma_2_1(env)
        out[fmt] = env.step(np.array([1.0, 1.0], dtype=np.float32))[4]
    _check_flat(out["flat"])
    assert out["flat"]["shield_active"] and out["flat"]["saturated"]
    assert np.abs(out["flat"]["requested_torques"]).max() > M
    _check_nested(out["flat"], out["nested"])


class OwnParallelStep(MultiTrackingEnv):
    """A PettingZoo env with its own ``step``: ShieldParallelWrapper shields inside it."""

    def step(self, actions):
        return super().step(actions)


@pytest.mark.parametrize("own_step", [False, True], ids=["env", "subclass"])
@pytest.mark.parametrize("shield", ["avoidance", "cbf-qp"])
def test_shield_parallel_wrapper_writes_flat_or_nested_keys(own_step, shield):
    cls = OwnParallelStep if own_step else MultiTrackingEnv
    whole = {**MULTI, "max_steps": 200}  # the whole episode: its conflict makes both act
    flat = ShieldParallelWrapper(cls(**whole), shield, "robot_1")
    nested = ShieldParallelWrapper(cls(info_format="nested", **whole), shield, "robot_1")
    assert flat.shielded_agents == nested.shielded_agents == {"robot_1"}
    diag = DIAGNOSTICS[True if shield == "avoidance" else shield]
    obs, infos = flat.reset(seed=0)
    _, infos_n = nested.reset(seed=0)
    reset = {a: _check_flat(infos[a], diag) for a in infos}
    for a in infos:
        _check_nested(infos[a], infos_n[a], f"reset, {a}")
    agent, active = TrackingAgent(), dict.fromkeys(flat.possible_agents, 0)
    while flat.agents:
        acts, _ = agent.predict(obs)
        obs, _, _, _, infos = flat.step(acts)
        _, _, _, _, infos_n = nested.step(acts)
        for a in infos:
            assert _check_flat(infos[a], diag) == reset[a], a
            _check_nested(infos[a], infos_n[a], a)
            active[a] += infos[a]["shield_active"]
    assert active["robot_0"] == 0 and active["robot_1"] > 0


def _equal(a, b, exact: bool, where: str):
    assert type(a) is type(b), f"{where}: {type(a)} != {type(b)}"
    if isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} != {list(b)}"
        for k in a:
            _equal(a[k], b[k], exact, f"{where}[{k!r}]")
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


@pytest.mark.parametrize("info_format", ["flat", "nested"])
def test_a_deep_copy_of_an_info_is_equal_and_independent(info_format):
    """StepInfo's deep copy (what SB3's DummyVecEnv takes of every info at every step) equals
    the info, shares no array with it, and a change of the copy leaves the info alone."""
    import copy
    import pickle

    from unicycle_env.world.columns import StepInfo

    env = gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=True,
                   info_format=info_format)
    env.reset(seed=0)
    info = env.step(np.float32([0.1, 0.2]))[4]
    assert type(info) is StepInfo and isinstance(info, dict)
    dup = copy.deepcopy(info)
    _equal(dup, info, exact=True, where="deepcopy")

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
    _equal(pickle.loads(pickle.dumps(info)), info, exact=True, where="pickle")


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
    _equal(env.step(a)[4], again.step(a)[4], exact=True, where="remade")


def test_a_finite_longdouble_beyond_float64_is_clipped_not_called_non_finite():
    from unicycle_env.actions import check_action

    big = np.array([1e300, 0.0], dtype=np.longdouble) * np.longdouble(1e100)
    if np.isfinite(big).all():  # a platform whose longdouble is wider than float64
        np.testing.assert_array_equal(check_action(big, (2,)), [1.0, 0.0])

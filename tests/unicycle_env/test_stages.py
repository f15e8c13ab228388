"""Each stage of the step, compiled == numpy, on random inputs (property tests).

The step is the stages of :data:`unicycle_env.world.consts.STAGES`; each has a numpy
implementation (:mod:`unicycle_env.world.stages`, the specification) and a compiled one
(:mod:`unicycle_env.world.kernels`) of the same signature. Here every stage runs alone on the
same random inputs — worlds of several scenarios (obstacles, movers, several vehicles, every
sensing error) in a random state: positions, speeds, estimates, tracks, dropout counters,
history, the earlier stages' columns and the switches all drawn at random — and both results
must be equal bit for bit: the arrays each stage updates in place and the columns it writes.
The filter stage's numpy twin is the filter's own ``filter`` (the paper's law, the CBF-QP and
its robust variant), as the world runs it. How the world composes the stages (one call, or
around a Python filter or a geometric noise) is checked at the end.
"""

from __future__ import annotations

import dataclasses as dc

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import unicycle_env  # noqa: F401
from unicycle_env import dynamics as dyn
from unicycle_env import multi_v0
from unicycle_env.safety import AvoidanceFilter, SafetyFilter
from unicycle_env.scenarios import make_scenario
from unicycle_env.sensing import SensingModel
from unicycle_env.world import RandomNoise, SensingNoise, World, stages
from unicycle_env.world import kernels as _accel
from unicycle_env.world.columns import (
    B_ACTIVE,
    F_ACT,
    F_DIAG,
    F_UFILT,
    F_UNOM,
    F_Z,
    F_ZDOT,
    N_BOOL,
)
from unicycle_env.world.observations import ObservationLayout

pytestmark = pytest.mark.skipif(not _accel.available(), reason="numba is not installed")

PROPERTY = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                    derandomize=True)


def _noisy(name, **options):
    """A scenario's first episode with every sensing error source switched on."""
    tpl = make_scenario(name, **options).sample(np.random.default_rng(0))
    model = SensingModel(delay=0.13, noise_radius=0.03, noise_std=0.01, quantization=0.02,
                         dropout_prob=0.3, max_dropout_time=0.1)
    return dc.replace(tpl, agents=tuple(dc.replace(a, sensing=model) for a in tpl.agents))


SCENARIOS = {
    "crossing-noisy": lambda: _noisy("crossing", n_agents=4, radius=1.2),
    "intruder": lambda: make_scenario("intruder"),      # a scripted mover
    "clutter": lambda: make_scenario("clutter"),        # static obstacles
    "paper-example2": lambda: make_scenario("paper-example2"),  # 1 s and 1.25 s delays
}
_WORLDS: dict = {}


def _world(name, shield="avoidance", B=5, rule="most_urgent") -> World:
    key = (name, repr(shield), B, rule)
    if key not in _WORLDS:
        w = World(SCENARIOS[name](), B, shield=shield, backend="numpy", rule=rule)
        w.reset(np.random.default_rng(0))
        _WORLDS[key] = w
    return _WORLDS[key]


def _random_sets(w: World, rng, p: float) -> np.ndarray:
    """``(B, N, C)`` random sets of entities (each vehicle's in increasing index, never
    itself, then −1), each entity in with probability ``p``, at most C."""
    B, N, E, C = w.B, w.N, w.E, w.slots
    out = np.full((B, N, C), -1, dtype=np.int64)
    for b in range(B):
        for i in range(N):
            pick = np.flatnonzero((rng.random(E) < p) & (np.arange(E) != i))[:C]
            out[b, i, :len(pick)] = pick
    return out


def _randomise(w: World, rng):
    """Random arrays of every kind a stage reads, around the world's episode."""
    B, N, E, H, C = w.B, w.N, w.E, w.H, w.slots
    st_ = [a.copy() for a in w._st]
    state, t, tick, key, ref, obst, mover, hist, nb, est, drops, sensed, nxt, over = st_
    scale = float(w.bounds["arena"]) / 3
    state[..., :2] += rng.normal(0.0, scale / 4, (B, N, 2))
    state[..., 2] = rng.uniform(-np.pi, np.pi, (B, N))
    state[..., 3] = rng.uniform(-1, 1, (B, N)) * w.params.v_max
    state[..., 4] = rng.uniform(-1, 1, (B, N)) * w.params.omega_max
    t[:] = rng.uniform(0, 50, B)
    tick[:] = rng.integers(0, 10**6, B)
    key[:] = rng.integers(0, 2**63, B, dtype=np.int64)
    centres = np.concatenate([state[..., :2], w.entity_positions()[:, N:]], axis=1)
    hist[:] = centres[:, None] + rng.normal(0.0, 0.3, (B, H, E, 2))
    z = dyn.front_point(state, w.L)
    nb[:] = _random_sets(w, rng, 0.7)
    sensed[:] = nb >= 0
    e = np.maximum(nb, 0)
    # estimates near the front points (inside R and h, so the filters act), some far
    near = z[:, :, None] + rng.normal(0.0, 0.4, (B, N, C, 2))
    far = centres[np.arange(B)[:, None, None], e]
    est[:] = np.where(sensed[..., None], np.where(rng.random((B, N, C, 1)) < 0.8, near, far),
                      0.0)
    drops[:] = np.where(sensed, rng.integers(0, 8, (B, N, C)), 0)
    nxt[:] = _random_sets(w, rng, 0.6)  # the search's sets (what the sense stage reads)
    over[:] = 0
    return st_


def _controls(w: World, rng):
    N = w.N
    torque = rng.random(N) < 0.4
    background = rng.random(N) < 0.3
    on = rng.random((w.B, N)) < 0.7 if rng.random() < 0.5 else (rng.random((1, N)) < 0.7)
    action = rng.uniform(-1.4, 1.4, (w.B, N, 2))  # beyond the box too (clipped)
    action[rng.random((w.B, N)) < 0.1] = 0.0
    return _readonly_switches((np.ascontiguousarray(action), torque & ~background, on,
                               background, bool(on.any()), int(rng.integers(0, w.H)),
                               bool(rng.random() < 0.8)))


def _readonly_switches(ctl):
    """The switches as the world passes them (read-only C bool arrays, as
    :class:`~unicycle_env.world.StepSwitches` holds them): the kernel's one signature, not a
    second compile for the tests."""
    out = list(ctl)
    for j in (1, 2, 3):
        out[j] = np.ascontiguousarray(out[j], dtype=bool)
        out[j].flags.writeable = False
    return tuple(out)


def _columns(w: World, rng, n_float):
    """The step's columns as the stages before a stage leave them: random actions, inputs on
    and beyond the disc (u° on the rim, and 0), front points and velocities of the state."""
    B, N = w.B, w.N
    f = rng.normal(0.0, 1.0, (B, N, n_float))
    b = rng.random((B, N, N_BOOL)) < 0.5
    mu = np.broadcast_to(w.mu_bar, (B, N))
    f[:, :, F_ACT:F_ACT + 2] = np.clip(f[:, :, F_ACT:F_ACT + 2], -1, 1)
    u = rng.normal(0.0, 1.0, (B, N, 2)) * mu[..., None]
    u[rng.random((B, N)) < 0.15] = 0.0
    rim = rng.random((B, N)) < 0.2
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    u = np.where(rim[..., None] & (n > 0), u / np.where(n > 0, n, 1.0) * mu[..., None], u)
    f[:, :, F_UNOM:F_UNOM + 2] = u
    n = np.linalg.norm(u, axis=-1)
    f[:, :, F_UFILT:F_UFILT + 2] = u * np.minimum(1.0, mu / np.where(n > 0, n, 1.0))[..., None]
    return f, b


def _draws(w: World, rng, n):
    """The sense stage's draws: the counter-based ones (made in the stage), or arrays given
    per slot for the sources that are on (a noise hook's)."""
    if rng.random() < 0.5:
        return (*_NONE, True)
    disc, gauss, drop = w._sources
    shape = (n, w.N, w.slots)
    return (rng.random(shape) if disc else _NONE[0], rng.random(shape) if disc else _NONE[1],
            rng.normal(0.0, 1.0, shape + (2,)) if gauss else _NONE[2],
            rng.random(shape) if drop else _NONE[3], False)


_NONE = (np.zeros((0, 0, 0)), np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 2)), np.zeros((0, 0, 0)))


def _view(w, n):
    from unicycle_env.world import SensingView

    return SensingView(w, np.arange(n), w.ptr)


def _both(w: World, first, last, seed, fc=None, layout=None):
    """Stage(s) ``first … last`` on the same random inputs, numpy and compiled: the arrays
    each run leaves, ``(st, out_f, out_b, obs, ptr, bad)`` per backend."""
    rng = np.random.default_rng(seed)
    st_ = _randomise(w, rng)
    ctl = _controls(w, rng)
    f, b = _columns(w, rng, w._plan.n_float)
    dr = _draws(w, rng, w.B)
    idx = np.arange(w.B, dtype=np.int64)
    if rng.random() < 0.3:  # a partial set of worlds, in any order (a reset's)
        idx = np.ascontiguousarray(rng.permutation(w.B)[:3], dtype=np.int64)
        dr = _draws(w, rng, len(idx))
    if layout is None:
        oc, obs = w._no_oc, np.zeros((0, 0, 0), np.float32)
    else:
        oc, obs = layout.stage_consts, np.zeros((w.B, w.N, layout.dim), np.float32)
    fc = w._plan.fc if fc is None else fc
    res = {}
    for name, run in (("numpy", stages.run), ("compiled", _accel.run_for(w.B))):
        s2 = tuple(a.copy() for a in st_)
        f2, b2, o2 = f.copy(), b.copy(), obs.copy()
        ptr, bad, over = run(first, last, idx, s2, ctl, w._c, fc, dr, f2, b2, oc, o2, w._work)
        res[name] = (s2, f2, b2, o2, ptr, bad, over)
    return res


def _assert_equal(res, where):
    a, b = res["numpy"], res["compiled"]
    names = ("state", "t", "tick", "key", "ref", "obst", "mover", "hist", "neighbours", "est",
             "drops", "sensed", "next", "over")
    for name, x, y in zip(names, a[0], b[0], strict=True):
        np.testing.assert_array_equal(x, y, err_msg=f"{where}: {name}")
    np.testing.assert_array_equal(a[1], b[1], err_msg=f"{where}: float columns")
    np.testing.assert_array_equal(a[2], b[2], err_msg=f"{where}: bool columns")
    np.testing.assert_array_equal(a[3], b[3], err_msg=f"{where}: observations")
    assert a[4:] == b[4:], where


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("stage", [0, 2, 3, 4, 5])
@given(seed=st.integers(0, 2**32 - 1))
@PROPERTY
def test_a_compiled_stage_equals_its_numpy_stage(scenario, stage, seed):
    w = _world(scenario)
    layout = ObservationLayout(w, 3) if stage == 5 else None
    res = _both(w, stage, stage, seed, layout=layout)
    _assert_equal(res, f"{scenario}, stage {stage}, seed {seed}")


@pytest.mark.filterwarnings("ignore:rule=.saturated_sum. is unsafe:UserWarning")
@pytest.mark.parametrize("scenario", ["crossing-noisy", "intruder", "clutter"])
@pytest.mark.parametrize("shield", ["avoidance", "avoidance:saturated_sum",
                                    "avoidance:normalised_sum", "cbf-qp", "cbf-qp-robust"])
@given(seed=st.integers(0, 2**32 - 1))
@PROPERTY
def test_the_compiled_filter_stage_equals_the_filters_own_filter(scenario, shield, seed):
    """Stage 1 compiled (the built-in filter's kernel) against the filter's ``filter`` as the
    world runs it on the numpy backend (:meth:`World.shield_inputs`): u, the flags and the
    diagnostics, on random estimates inside R, velocities, and inputs on and off the rim
    (the paper's law with each composition rule, the CBF-QP and its robust variant)."""
    shield, _, rule = shield.partition(":")
    rule = rule or "most_urgent"
    w = _world(scenario, shield, B=6, rule=rule)
    wc = World(SCENARIOS[scenario](), 6, shield=shield, backend="compiled", rule=rule)
    rng = np.random.default_rng(seed)
    st_ = _randomise(w, rng)
    for a, x in zip(w._st, st_, strict=True):  # the numpy world at the random state
        a[...] = x
    on = rng.random((w.B, w.N)) < 0.8
    f, b = _columns(w, rng, w._plan.n_float)
    f[:, :, F_Z:F_Z + 2] = w.front_points()
    f[:, :, F_ZDOT:F_ZDOT + 2] = w.front_velocities()
    f[:, :, F_DIAG:] = 0.0
    b[:, :, B_ACTIVE] = False
    u_in = f[:, :, F_UFILT:F_UFILT + 2].copy()
    ctl = _readonly_switches((np.zeros((w.B, w.N, 2)), np.zeros(w.N, bool), on,
                              np.zeros(w.N, bool), bool(on.any()), w.ptr, True))
    s2 = tuple(a.copy() for a in st_)
    _accel.run_for(w.B)(1, 1, np.arange(w.B, dtype=np.int64), s2, ctl, wc._c, wc._plan.fc,
                        tuple(RandomNoise().draws(rng, _view(w, w.B))), f, b, w._no_oc,
                        np.zeros((0, 0, 0), np.float32), w._work)
    u, active, diag = w.shield_inputs(u_in, on)
    where = f"{scenario}, {shield}, seed {seed}"
    np.testing.assert_array_equal(f[:, :, F_UFILT:F_UFILT + 2], u, err_msg=where)
    np.testing.assert_array_equal(b[:, :, B_ACTIVE], active, err_msg=where)
    for j, name in enumerate(w.filter.diagnostics):
        np.testing.assert_array_equal(f[:, :, F_DIAG + j], diag[name], err_msg=f"{where} {name}")
    for x, y in zip(st_, s2, strict=True):  # the filter changes nothing of the world
        np.testing.assert_array_equal(x, y, err_msg=where)


def test_the_filter_stage_acts_in_the_property_tests():
    """The random inputs make every built-in filter act, and the CBF-QP need slack."""
    acted, slack = {}, 0.0
    for shield in ("avoidance", "cbf-qp"):
        w = _world("crossing-noisy", shield, B=6)
        rng = np.random.default_rng(7)
        for a, x in zip(w._st, _randomise(w, rng), strict=True):
            a[...] = x
        u, active, diag = w.shield_inputs(_columns(w, rng, w._plan.n_float)[0][
            :, :, F_UFILT:F_UFILT + 2], np.ones((w.B, w.N), bool))
        acted[shield] = active.mean()
        if shield == "cbf-qp":
            slack = diag["slack"].max()
    assert min(acted.values()) > 0.3 and slack > 0


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@given(seed=st.integers(0, 2**32 - 1))
@PROPERTY
def test_the_fused_stages_equal_the_stages_one_by_one(scenario, seed):
    """One compiled call of the stages 0, 2 … 5 equals them in three calls one after the other
    (the composition the world uses when it fuses, and when it splits around a hook)."""
    w = _world(scenario)
    w_none = _world(scenario, "none")
    layout = ObservationLayout(w_none, 2)
    rng = np.random.default_rng(seed)
    st_ = _randomise(w_none, rng)
    ctl = _controls(w_none, rng)
    ctl = _readonly_switches((ctl[0], ctl[1], np.zeros_like(ctl[2]), ctl[3], False, ctl[5],
                              ctl[6]))
    f, b = _columns(w_none, rng, w_none._plan.n_float)
    dr = _draws(w_none, rng, w.B)
    idx = np.arange(w.B, dtype=np.int64)
    run = _accel.run_for(w.B)
    outs = []
    for split in (False, True):
        s2, f2, b2 = tuple(a.copy() for a in st_), f.copy(), b.copy()
        obs = np.zeros((w.B, w.N, layout.dim), np.float32)
        args = (s2, ctl, w_none._c, w_none._plan.fc, dr, f2, b2, layout.stage_consts, obs,
                w_none._work)
        if split:
            run(0, 0, idx, *args)
            ptr, _, _ = run(2, 2, idx, *args)
            c2 = ctl[:5] + (ptr, ctl[6])
            args = (s2, c2) + args[2:]
            run(3, 5, idx, *args)
        else:
            ptr, _, _ = run(0, 5, idx, *args)
        outs.append((s2, f2, b2, obs, ptr))
    for x, y in zip(outs[0][0], outs[1][0], strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(outs[0][1:4], outs[1][1:4], strict=True):
        np.testing.assert_array_equal(x, y)
    assert outs[0][4] == outs[1][4]


# --- how the world composes the stages ------------------------------------------------------
class Louder(SensingNoise):
    """Every disc-noise sample at the rim, pointing away from the vehicle (geometric)."""

    def draws(self, rng, view):
        d = RandomNoise().draws(rng, view)
        away = view.delayed_centres - view.front_points[:, :, None, :]
        turn = (np.arctan2(away[..., 1], away[..., 0]) + np.pi) / (2 * np.pi)
        return d._replace(u=np.ones(view.shape) if d.u.size else d.u,
                          turn=turn if d.u.size else d.turn)


class PassThrough(SafetyFilter):
    def filter(self, inputs):
        return inputs.u_nominal.copy()


@pytest.mark.parametrize("noise", [None, "louder"])
@pytest.mark.parametrize("shield", ["avoidance", "python", "cbf-qp", "none"])
def test_every_plan_plays_the_numpy_specification(shield, noise):
    """With a built-in or a Python filter, the built-in or a geometric noise, the compiled
    world (one call, or split around the hooks) plays the numpy world's episode bit for bit."""
    filt = {"python": PassThrough()}.get(shield, shield)
    runs = {}
    for backend in ("numpy", "compiled"):
        w = World(_noisy("crossing", n_agents=4, radius=1.2), 3, shield=filt, backend=backend,
                  noise=Louder() if noise else None)
        layout = ObservationLayout(w)
        rng = np.random.default_rng(1)
        w.reset(rng)
        arng = np.random.default_rng(2)
        sw = w.switches(torque=np.array([True, False, False, False]),
                        background=np.array([False, False, True, False]))
        rows = []
        for _ in range(250):
            out = w.step(arng.uniform(-0.5, 0.5, (3, 4, 2)) + [0.0, 0.6], rng, switches=sw,
                         layout=layout)
            rows.append((out.f, out.b, out.obs, w.state.copy(), w.est.copy()))
        runs[backend] = (rows, w.plan)
    if noise is None and shield in ("avoidance", "cbf-qp", "none"):
        assert runs["compiled"][1].calls == 1
    else:
        assert runs["compiled"][1].calls >= 2
    for k, (a, b) in enumerate(zip(*(r[0] for r in runs.values()), strict=True)):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"step {k}")
    acted = sum(r[1][..., B_ACTIVE].sum() for r in runs["numpy"][0])
    assert acted > 0 if shield != "none" else acted == 0


def test_a_geometric_noise_runs_and_its_draws_are_checked():
    w = World("paper-example1", 1, noise=Louder())
    assert w.plan.noise == "python"
    rng = np.random.default_rng(0)
    w.reset(rng)

    class OffTheDisc(SensingNoise):
        def draws(self, rng, view):
            d = RandomNoise().draws(rng, view)
            return d._replace(u=2.0 * np.ones(view.shape))

    w = World(_noisy("crossing", n_agents=3), 1, noise=OffTheDisc())
    with pytest.raises(ValueError, match="u must lie in \\[0, 1\\]"):
        w.reset(rng)
    with pytest.raises(TypeError, match="SensingNoise"):
        World("paper-example1", 1, noise=lambda rng, view: None)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_counter_draws_are_uniform_and_the_same_everywhere(seed):
    """The built-in draws are a function of (key, step, vehicle, entity, channel) only: the
    compiled chain equals the numpy term bit for bit, the values are uniform on [0, 1)
    (Kolmogorov–Smirnov), the channels and neighbouring counters uncorrelated; a view's
    :class:`RandomNoise` arrays are those numbers at its slots' entities. The disc noise
    turns a draw v into the angle −π + 2π·v: ``rng.uniform(-π, π)``'s angles bit for bit."""
    from scipy import stats

    from unicycle_env.sensing import counter_uniform_terms, disc_noise_terms
    from unicycle_env.world.kernels import _dnoise, _draw, _stream, _vehicle

    rng = np.random.default_rng(seed)
    n = 20000
    key = np.uint64(rng.integers(0, 2**63))
    tick, i, e = (rng.integers(0, 10**6, n), rng.integers(0, 4096, n), rng.integers(0, 5000, n))
    ch = rng.integers(0, 5, n)
    u = counter_uniform_terms(key, tick, i, e, ch)
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    # the compiled chain in its three links (the world's, the vehicle's, the draw's; numba
    # returns a uint64 as a Python int, typed int64 again below 2**63: hence np.uint64)
    assert all(_draw(np.uint64(_vehicle(np.uint64(_stream(key, tick[k])), i[k])), e[k],
                     ch[k]) == u[k] for k in range(500))
    nxt = counter_uniform_terms(key, tick, i, e + 1, ch)
    other = counter_uniform_terms(key, tick, i, e, (ch + 1) % 5)
    assert abs(np.corrcoef(u, nxt)[0, 1]) < 0.05 and abs(np.corrcoef(u, other)[0, 1]) < 0.05
    w = World(_noisy("crossing", n_agents=4), 3)
    w.reset(rng)
    view = _view(w, 3)
    d = RandomNoise().draws(None, view)
    ent = view.entities
    b_, i_, s_ = np.nonzero(ent >= 0)
    want = counter_uniform_terms(w.key[b_], w.tick[b_], i_, ent[b_, i_, s_], 0)
    np.testing.assert_array_equal(d.u[b_, i_, s_], want)
    big = np.random.default_rng(seed).random(10**5)
    ang = np.random.default_rng(seed).uniform(-np.pi, np.pi, 10**5)
    nx, ny = disc_noise_terms(1.0, 1.0, big)
    np.testing.assert_array_equal(nx, np.cos(ang))
    np.testing.assert_array_equal(ny, np.sin(ang))
    for v, want_ in zip(big[:2000], zip(nx[:2000], ny[:2000], strict=True), strict=True):
        assert _dnoise(1.0, 1.0, v) == want_  # the compiled term, one value at a time


@pytest.mark.parametrize("B", [2, _accel.PARALLEL_MIN_WORLDS])
def test_a_non_finite_state_raises(B):
    """The stages count the vehicles whose state is no longer finite (serial and parallel);
    the step raises FloatingPointError naming the first, in the world and in the envs."""
    w = World("clutter", B)
    rng = np.random.default_rng(0)
    w.reset(rng)
    w.state[B - 1, 0, 4] = np.inf
    with pytest.raises(FloatingPointError, match=f"world {B - 1}, vehicle 0"):
        w.step(np.zeros((B, w.N, 2)), rng)
    env = gym.make("unicycle_env/Tracking-v0", scenario="clutter", shield=True)
    env.reset(seed=0)
    env.unwrapped.world.state[0, 0, 3] = np.nan
    with pytest.raises(FloatingPointError, match="world 0, vehicle 0"):
        env.step(np.zeros(2, np.float32))


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
@pytest.mark.parametrize("which", ["built-in", "python"])
def test_a_state_edited_non_finite_raises_the_same_error_whatever_runs_the_filter(backend, which):
    """A vehicle's position edited to NaN before a step, among vehicles that sense it: the
    non-finite inputs the filter stage gets are the state's fault, so every backend and filter
    raises the step's FloatingPointError (the numpy stages raised the filter's ValueError)."""
    w = World("crossing", 2, backend=backend,
              shield="avoidance" if which == "built-in" else PassThrough())
    rng = np.random.default_rng(0)
    w.reset(rng)
    w.state[:, :, :2] = [[0.0, 0.0], [0.6, 0.0], [0.0, 0.6], [0.6, 0.6]]  # within R of each other
    w.hist[:] = w.entity_positions()[:, None]
    w.sense(rng)
    assert w.sensed[1].any()
    w.state[1, 2, 0] = np.nan
    with pytest.raises(FloatingPointError, match="world 1, vehicle 2 is not finite"):
        w.step(np.zeros((2, w.N, 2)), rng)


def test_switches_are_made_for_the_filter_and_masks_are_read_only():
    w = World("crossing", 2)
    sw = w.switches()
    w.set_filter("cbf-qp")
    with pytest.raises(ValueError, match="made for another world or filter"):
        w.step(np.zeros((2, w.N, 2)), np.random.default_rng(0), switches=sw)
    # advance trusts its arguments' values, not their kinds: what the compiled stages would
    # misread (another world's switches or layout, an action of another dtype or layout) is
    # refused before any stage runs
    other = World(make_scenario("crossing", n_agents=3), 2)
    rng = np.random.default_rng(0)
    w.reset(rng)
    sw = w.switches()
    for bad in (np.zeros((2, w.N, 2), np.float32), np.zeros((2, w.N, 4))[..., ::2],
                np.zeros((2, w.N + 1, 2))):
        with pytest.raises(ValueError, match="advance needs a C-contiguous float64 action"):
            w.advance(bad, rng, sw)
    with pytest.raises(ValueError, match="another world"):
        w.advance(np.zeros((2, w.N, 2)), rng, other.switches())
    with pytest.raises(ValueError, match="layout belongs to another world"):
        w.advance(np.zeros((2, w.N, 2)), rng, sw, ObservationLayout(other))
    with pytest.raises(TypeError, match="booleans"):
        w.switches(shielded=np.ones(w.N))
    env = gym.make("unicycle_env/Tracking-v0", scenario="crossing", action_type="wheel_torque")
    with pytest.raises(ValueError, match="read-only"):
        env.unwrapped.torque_mask[1] = True
    with pytest.raises(AttributeError):
        env.unwrapped.torque_mask = np.zeros(4, bool)
    par = multi_v0.parallel_env(scenario="crossing", n_agents=3)
    with pytest.raises(ValueError, match="read-only"):
        par.torque_mask[0] = True


def test_an_empty_subclass_keeps_the_compiled_stage_and_a_changed_one_does_not():
    class Same(AvoidanceFilter):
        pass

    class Other(AvoidanceFilter):
        diagnostics = ("V", "extra")

        def filter(self, inputs):
            u, d = AvoidanceFilter.filter(self, inputs)
            return u, {**d, "extra": np.zeros(inputs.on.shape)}

    assert World("crossing", 1, shield=Same(), backend="compiled").plan.filter == "compiled"
    assert World("crossing", 1, shield=Other(), backend="compiled").plan.filter == "python"
    assert World("crossing", 1, shield="cbf-qp-robust",
                 backend="compiled").plan.filter == "compiled"
    assert World("crossing", 1, backend="numpy").plan == ("numpy", "python", "numpy", 2)


@given(seed=st.integers(0, 2**32 - 1), given_active=st.booleans())
@PROPERTY
def test_the_compiled_filter_epilogue_equals_its_numpy_twin(seed, given_active):
    """What the world enforces around a Python filter's u (bounded onto the disc, huge vectors
    first scaled, u° kept where inactive or off), compiled == numpy bit for bit, on inputs
    inside, on and far beyond the rim, equal to u° or not."""
    rng = np.random.default_rng(seed)
    B, N = 4, 5
    mu = rng.uniform(0.1, 2.0, N)
    u_nom = rng.normal(0.0, 1.0, (B, N, 2)) * mu[:, None]
    u = u_nom + rng.normal(0.0, 1.0, (B, N, 2)) * rng.choice([0.0, 0.1, 3.0, 1e200], (B, N, 1))
    u[rng.random((B, N)) < 0.2] = 0.0
    on = rng.random((B, N) if rng.random() < 0.5 else (1, N)) < 0.7
    active = rng.random((B, N)) < 0.5
    a = stages.filter_epilogue(u, u_nom, mu, on, active, given_active)
    b = _accel.filter_epilogue(u, u_nom, mu, on, active, given_active)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert np.all(np.linalg.norm(a[0], axis=-1) <= np.maximum(
        mu * (1 + 1e-12), np.linalg.norm(u_nom, axis=-1)))


def test_what_the_compiled_stages_trust_cannot_be_changed_from_outside():
    """The holes an attack found in the closed World, each closed: its own attributes (filter,
    noise, history slot, plan) cannot be assigned; a layout and switches are immutable; a
    refused filter leaves the world and the env as they were; repeated world indices are
    refused; a copy keeps its constants read-only; a class run compiled refuses patches."""
    import copy

    from unicycle_env.safety.cbf import CBFQPFilter
    from unicycle_env.world.observations import ObservationLayout

    w = World("crossing", 2)
    for name, value in (("filter", CBFQPFilter()), ("noise", RandomNoise()), ("ptr", 10 ** 7),
                        ("_plan", None), ("_noise_builtin", False)):
        with pytest.raises(AttributeError, match="World is closed"):
            setattr(w, name, value)
    layout = ObservationLayout(w, 4)
    with pytest.raises(dc.FrozenInstanceError):
        layout.n_neighbours = 1
    sw = w.switches()
    with pytest.raises(AttributeError, match="immutable"):
        sw.on = np.ones((1, w.N), bool)
    with pytest.raises(ValueError, match="read-only"):
        sw.on[0, 0] = True
    with pytest.raises(TypeError, match="made by World.switches"):
        type(sw)(sw.torque, sw.on, sw.background, True, w.filter, sw.on_full, w)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="distinct"):
        w.sense(rng, [0, 0])
    with pytest.raises(ValueError, match="distinct"):
        w.reset(rng, [1, 1])

    slow = World("crossing", 1, shield="none", control_dt=0.18)
    with pytest.raises(ValueError, match="control_dt"):
        slow.set_filter(CBFQPFilter())
    assert slow.plan.filter == "none"
    slow.reset(rng)
    slow.step(np.zeros((1, slow.N, 2)), rng)
    env = multi_v0.parallel_env(scenario="crossing", control_dt=0.18, shield=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="control_dt"):
        env.set_safety_filter("cbf-qp")
    assert env.world.plan.filter == "none"
    env.step({a: np.zeros(2, np.float32) for a in env.agents})

    # placed by hand, then sensed there (exact sensing: no delay, no noise)
    from unicycle_env.scenarios import conditioned

    exact = World(conditioned("crossing", "exact"), 2)
    exact.reset(rng)
    placed = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3], [0.3, 0.3]])
    exact.state[0, :, :2] = placed
    exact.sense(rng, [0])
    assert exact.sensed[0].sum() == exact.N * (exact.N - 1)
    assert np.array_equal(exact.estimates_by_entity()[0, 0, 1], placed[1])

    for twin in (copy.deepcopy(w),):
        for arr in (twin.mu_bar, twin.gain_r, twin.consts.vp):
            with pytest.raises(ValueError, match="read-only"):
                arr[...] = 1.0

    if _accel.enabled():
        class Mine(AvoidanceFilter):
            pass

        assert World("crossing", 1, shield=Mine()).plan.filter == "compiled"
        for cls in (Mine, AvoidanceFilter):
            with pytest.raises(AttributeError, match="runs a .* compiled"):
                cls.filter = lambda self, inputs: inputs.u_nominal
        Mine.name = "mine"  # the registered name stays settable



@pytest.mark.parametrize("n", [0, 1, 2, 5, 16, 17, 40, 257])
def test_the_kernels_sort_orders_like_numpy(n):
    rng = np.random.default_rng(n)
    a = rng.permutation(3 * n + 5)[: n + 3].astype(np.int64)  # distinct, some left beyond n
    want = np.concatenate([np.sort(a[:n]), a[n:]])
    _accel._sort_ints(a, n)
    assert a.tolist() == want.tolist()

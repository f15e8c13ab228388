"""What an adversarial review of the CBF-QP filter (safety/cbf.py, safety/qp2.py, the fused
compiled step) found, kept as tests: each failed on the code as reviewed and asserts the
documented behaviour — a body contact inside the certified assumptions (the adversary's action
sequence, replayed), patched methods (run as Python, or refused once compiled), the wrapper's
inputs, the solver's tolerance, huge slacks, non-finite rows, phantom interventions on the
rim, and the replay of a CBF counter-example.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import unicycle_env  # noqa: F401  (registers the envs)
from tests.helpers import compiled_qp_solve
from unicycle_env.safety import CBFQPFilter
from unicycle_env.safety.avoidance import clip_to_disc
from unicycle_env.safety.qp2 import solve
from unicycle_env.world import World
from unicycle_env.world import kernels as _accel

compiled = pytest.mark.skipif(not _accel.enabled(), reason="compiled backend off")


# --- helpers ---------------------------------------------------------------------------------
def _rollout(backend, make_filter, mutate=None, steps=300, B=2, scenario="crossing"):
    """Run ``steps`` steps (law (10) for every vehicle) and return the final state and the
    number of active shield steps; ``mutate(filter)`` is applied after 5 steps."""
    old = _accel.BACKEND
    _accel.BACKEND = backend
    try:
        f = make_filter()
        w = World(scenario, B, shield=f)
        rng = np.random.default_rng(3)
        w.reset(rng)
        active = 0
        for t in range(steps):
            if mutate is not None and t == 5:
                mutate(f)
            out = w.step(np.zeros((B, w.N, 2)), rng, background=np.ones(w.N, bool))
            active += int(out["shield_active"].sum())
        return w.state.copy(), active
    finally:
        _accel.BACKEND = old


def _never_constrain(original):
    def constraints(*args):
        a, b, mask = original(*args)
        return a, b, mask & False  # the user's filter never constrains anything
    return constraints


# --- 2. the compiled step must not bypass a user's change ----------------------------------
@compiled
def test_an_instance_patch_of_constraints_runs_its_python_on_both_backends():
    """A filter whose ``constraints`` is patched before it is set has no compiled stage: its
    Python runs on both backends (never active here), alike."""
    def make():
        f = CBFQPFilter()
        f.constraints = _never_constrain(f.constraints)
        return f

    s_np, a_np = _rollout("numpy", make)
    s_c, a_c = _rollout("auto", make)
    assert a_np == 0
    assert a_c == a_np and np.array_equal(s_c, s_np), (a_np, a_c)


@compiled
def test_a_class_patch_of_constraints_is_not_bypassed():
    """A class patched before any World runs it compiled has no compiled stage; once a World
    runs an instance compiled, the class (and its bases) refuse patches instead of letting the
    compiled worlds go stale."""
    class Patched(CBFQPFilter):
        pass

    Patched.constraints = _never_constrain(CBFQPFilter.constraints)
    assert World("crossing", 1, shield=Patched()).plan.filter == "python"
    s_np, a_np = _rollout("numpy", Patched)
    s_c, a_c = _rollout("auto", Patched)
    assert a_c == a_np == 0 and np.array_equal(s_c, s_np), (a_np, a_c)

    class Later(CBFQPFilter):
        pass

    assert World("crossing", 1, shield=Later()).plan.filter == "compiled"
    for cls in (Later, CBFQPFilter):
        with pytest.raises(AttributeError, match="runs a .* compiled"):
            cls.constraints = _never_constrain(CBFQPFilter.constraints)
        with pytest.raises(AttributeError, match="runs a .* compiled"):
            cls.filter = lambda self, inputs: inputs.u_nominal


@compiled
def test_a_patch_after_the_filter_is_set_is_refused_not_ignored():
    """A world runs a built-in filter from what it read when the filter was set: a later
    patch of ``distances`` or ``constraints`` raises instead of being silently ignored."""
    f = CBFQPFilter()
    World("crossing", 1, shield=f)
    for name, value in (("distances", lambda r, Delta, hold, clear: 3.0 * np.asarray(r)),
                        ("constraints", _never_constrain(f.constraints))):
        with pytest.raises(AttributeError, match="runs this filter compiled"):
            setattr(f, name, value)


# --- 1. the solver ---------------------------------------------------------------------------
def test_a_slack_row_does_not_loosen_the_feasibility_tolerance():
    """TOL is relative to max |b| over *every* applying row, so a row that can never bind
    (b = -1e9) makes the tolerance 1 and x >= 0.5 is ignored: u = (0, 0) instead of (0.5, 0).
    An error > 1e-6 already from |b| ~ 1e3 (e.g. gamma ~ 1e3 and a far entity)."""
    u0 = np.zeros((1, 2))
    a = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    b = np.array([[0.5, -1e9]])
    u, s = solve(u0, a, b, np.array([1.0]))
    np.testing.assert_allclose(u[0], [0.5, 0.0], atol=1e-6)
    if _accel.available():
        uc, _ = compiled_qp_solve(u0, a, b, np.array([1.0]))
        np.testing.assert_allclose(uc[0], [0.5, 0.0], atol=1e-6)


def test_a_finite_infeasible_program_has_a_finite_solution():
    """Slack >> rho: the relaxed row b - s* misses the disc by a rounding error larger than the
    tolerance (relative to the relaxed data), and solve returns NaN (documented: u within the
    disc). Found by random search (one row, rho = 1e-6)."""
    u0 = np.array([[-1.3668491503768708e-08, -1.1132698365979076e-08]])
    a = np.array([[[54525409.82570231, 83827082.03998995]]])
    b = np.array([[2.5451994957875795e+09]])
    rho = np.array([1e-06])
    u, s = solve(u0, a, b, rho)
    assert np.isfinite(u).all(), (u, s)
    if _accel.available():
        uc, sc = compiled_qp_solve(u0, a, b, rho)
        assert np.isfinite(uc).all(), (uc, sc)


@pytest.mark.parametrize("where", ["b_inf", "b_nan", "a_nan"])
def test_non_finite_rows_are_refused_by_both_solvers(where):
    """A NaN or infinite row reads as satisfied or violated depending on the comparison: the
    spec and the compiled solver both refuse it, naming the argument."""
    u0 = np.array([[0.3, 0.2]])
    a = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    b = np.array([[0.5, 0.1]])
    if where == "b_inf":
        b[0, 0] = np.inf
    elif where == "b_nan":
        b[0, 0] = np.nan
    else:
        a[0, 0, 0] = np.nan
    name = "a" if where == "a_nan" else "b"
    with pytest.raises(ValueError, match=f"{name} must be finite"):
        solve(u0, a, b, np.array([1.0]))
    if _accel.available():
        with pytest.raises(ValueError, match=f"{name} must be finite"):
            compiled_qp_solve(u0, a, b, np.array([1.0]))


def test_a_nominal_input_on_the_rim_with_slack_constraints_is_left_as_it_is():
    """clip_to_disc leaves a vector 1 ulp above the rim; the solver accepts u° then rescales it
    onto the rim, so u != u° by 1 ulp and CBFQPFilter counts an intervention (``active``;
    about 5.7 % of saturated nominal inputs with any constraint applying)."""
    u0 = clip_to_disc(np.array([[np.cos(0.17), np.sin(0.17)]]) * 1.3, 1.3)
    u, s = solve(u0, np.array([[[1.0, 0.0]]]), np.array([[-100.0]]), np.array([1.3]))
    assert s[0] == 0.0
    np.testing.assert_array_equal(u, u0)  # the filter's 'active' is (u != u0).any()


# --- 4. valid options ------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_a_large_but_valid_gamma_does_not_crash_the_step(backend):
    """gamma=1e9 passes check_options; at step ~54 of paper-example2 the program's slack is so
    large that qp2 returns NaN: numpy raises ValueError (non-finite u), the compiled step
    leaves the world's state NaN and raises FloatingPointError."""
    if backend == "auto" and not _accel.enabled():
        pytest.skip("compiled backend off")
    old = _accel.BACKEND
    _accel.BACKEND = backend
    try:
        w = World("paper-example2", 2, shield=CBFQPFilter(gamma=1e9, robust=True))
        rng = np.random.default_rng(0)
        w.reset(rng)
        for _ in range(120):
            w.step(np.zeros((2, w.N, 2)), rng, background=np.ones(w.N, bool))
        assert np.isfinite(w.state).all()
    finally:
        _accel.BACKEND = old


# --- 5. the same filter inputs on every path -------------------------------------------------
@pytest.mark.parametrize("shield", ["cbf-qp", "cbf-qp-robust"])
def test_shield_wrapper_over_wrappers_equals_the_shield_inside_the_step(shield):
    """A ShieldWrapper over a wrapped env (gym.make adds OrderEnforcing) filters inside the
    env's own step, so the CBF's reciprocal split (it reads ``inputs.on``: beta = 1/2 against
    a shielded vehicle) sees every shielded vehicle at once, as with gym.make(shield=...)
    (when the wrapper filtered the ego apart, the trajectories differed from step 111 on)."""
    from unicycle_env.envs.shield import ShieldWrapper

    def run(wrapped):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if wrapped:
                env = ShieldWrapper(gym.make("unicycle_env/Tracking-v0",
                                             scenario="paper-example2"), shield)
            else:
                env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example2",
                               shield=shield)
            env.reset(seed=3)
            rng = np.random.default_rng(1)
            states = []
            for _ in range(300):
                env.step(rng.uniform(-1, 1, 2))
                states.append(env.unwrapped.world.state.copy())
            return np.array(states)

    np.testing.assert_array_equal(run(True), run(False))


# --- 3. the safety claim ---------------------------------------------------------------------
CONTACT_KNOTS = [
    [-0.44136043094234545, 0.1949633156923957], [-0.27935223854158414, -0.19643397247344588],
    [-0.2887663204389177, 0.10205565877537436], [0.2481275779823502, 0.02180343176708141],
    [-0.6994756938371072, -0.2896494369218406], [0.5276742996641102, -0.0677534498321035],
    [-0.4842932545574128, -0.3657365871486743], [0.6488370731322665, -0.4297355082733125],
    [-0.4555405286310831, -0.4675616016717979], [1.0, -0.27069138022800027],
    [0.6258073998465002, -0.24137192105072525], [0.45224093228484125, -0.3899109843089841],
    [-0.9515846514980393, 0.3553694731613414], [-0.5612655798018001, 0.7952008797310235],
    [0.22472619686136894, 0.07664536492104551], [0.5982872066250455, -1.0]]


@pytest.mark.parametrize("shield", ["avoidance", "cbf-qp-robust"])
def test_no_collision_inside_the_certified_assumptions(shield):
    """Example 1 at 50 Hz, acceleration actions, the adversary's in-bound worst-case sensing,
    every step within Lemma 2.1's bounds (certified=True): an open-loop sequence found by the
    cross-entropy adversary (unicycle_env.train.adversary, linear knots, seed 1) makes cbf-qp-robust
    keep the front point 7 mm outside r (no violation) while the vehicle *reverses* into an
    obstacle: the bodies overlap by 2.3 mm at t = 47.9 s (contact = a collision, 'unsafe' in
    every table). The design's r = 0.443 m < L + (d + d_obs)/2 = 0.453 m, so a filter that
    holds the front point at r + Δ_hold does not keep the bodies apart; the paper's law keeps
    a 0.19 m body gap on the same actions."""
    from unicycle_env.train.adversary import _rollout as adv_rollout
    from unicycle_env.train.adversary import _setup
    from unicycle_env.train.certify import adversarial_cases

    name, opts = adversarial_cases(1)[0]
    assert name == "inside: Example 1, acceleration, 50 Hz"
    x = np.array(CONTACT_KNOTS).reshape(16, 1, 2)
    setup = _setup(opts["scenario"], action_type="acceleration", control_dt=opts["control_dt"],
                   knots=16, horizon=None, sensing="worst", seed=1, rule="most_urgent",
                   shield=True, interpolation="linear", controlled="first", substeps=4,
                   allow_unsafe_period=False, speed_limit="lemma21", safety_filter=shield)
    w = setup.world(1)
    r = adv_rollout(setup, w, x[None], np.random.default_rng([1, 1]))
    assert r["margin"][0] >= 0.0  # no avoidance violation (holds)
    assert not r["contact"][0], "the bodies touched inside the certified assumptions"


def test_evaluate_knots_replays_a_cbf_counter_example():
    """unicycle_env.train.adversary.evaluate_knots: 'with the options of search' — but safety_filter
    is not one of them (ValueError: unknown option), so a counter-example found with
    search(..., safety_filter='cbf-qp-robust') cannot be replayed (it would silently need the
    private _setup/_rollout)."""
    from unicycle_env.train.adversary import evaluate_knots

    x = np.array(CONTACT_KNOTS).reshape(16, 1, 2)
    out = evaluate_knots("paper-example1", x, horizon=1.0, sensing="worst", seed=1,
                         safety_filter="cbf-qp-robust")
    assert out["margin"].shape == (1,)

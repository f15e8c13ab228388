"""References: analytic derivatives, batching, and the Theorem 3.1 feasibility check."""

import numpy as np
import pytest

from unicycle_env.params import PRESETS
from unicycle_env.trajectories import Circle, FigureEight, SetPoint, WaypointPath, feasibility

TRAJS = [
    Circle(radius=1.5, omega=np.pi / 45),
    Circle(radius=1.0, omega=-np.pi / 40, center=(0.5, -0.2), phase=0.3),
    FigureEight(A=3.0, B=1.5, omega=np.pi / 230),
    FigureEight(A=-2.5, B=-1.25, omega=0.05),
    WaypointPath(waypoints=((0, 0), (1, 0.5), (2, -0.5), (2.5, 1.0)), speed=0.2),
]


@pytest.mark.parametrize("traj", TRAJS, ids=lambda t: type(t).__name__)
def test_derivatives_match_finite_differences(traj):
    t = np.linspace(0.3, 20.0, 97)
    h = 1e-4
    z, zd, zdd = traj(t)
    zp, zdp, _ = traj(t + h)
    zm, zdm, _ = traj(t - h)
    np.testing.assert_allclose(zd, (zp - zm) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(zdd, (zdp - zdm) / (2 * h), atol=1e-7)
    assert z.shape == zd.shape == zdd.shape == (97, 2)


def test_waypoint_path_passes_waypoints_and_rests():
    pts = np.array([(0, 0), (1, 0.5), (2, -0.5)], dtype=float)
    path = WaypointPath(waypoints=pts, speed=0.25, t0=2.0)
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    knots = 2.0 + np.concatenate([[0], np.cumsum(chords / 0.25)])
    z, zd, zdd = path(knots)
    np.testing.assert_allclose(z, pts, atol=1e-12)
    np.testing.assert_allclose(zdd, 0.0, atol=1e-12)
    z_late, zd_late, _ = path(np.array([knots[-1] + 5.0, knots[0] - 1.0]))
    np.testing.assert_allclose(z_late, [pts[-1], pts[0]])
    np.testing.assert_allclose(zd_late, 0.0)
    with pytest.raises(ValueError, match="waypoints"):
        WaypointPath(waypoints=((0, 0),))


def test_batched_parameters():
    c = Circle(radius=np.array([1.0, 2.0]), omega=np.array([0.1, -0.2]))
    t = np.linspace(0, 5, 7)[:, None]
    z, zd, zdd = c(t)
    assert z.shape == (7, 2, 2)
    z1, _, _ = Circle(radius=2.0, omega=-0.2)(t[:, 0])
    np.testing.assert_allclose(z[:, 1], z1)
    sp = SetPoint(point=np.array([[1.0, 1.0], [-1.0, -1.0]]))
    z, zd, zdd = sp(t)
    assert z.shape == (7, 2, 2) and not zd.any() and not zdd.any()


def test_feasibility_of_example_references():
    p1, p2 = PRESETS["paper-example1"], PRESETS["paper-example2"]
    f = feasibility(Circle(1.5, np.pi / 45), p1.k, p1.mu_bar, 0.7)
    assert f.feasible and 0 < f.margin < 2e-3  # the paper's G = 0.7 is nearly the largest feasible
    # notes §2: max ‖z̈d + k żd‖ ≈ 0.467 <= mu_bar − G = 0.938 − 0.469 for Example 2's vehicle 1.
    f2 = feasibility(FigureEight(3.0, 1.5, np.pi / 230), p2.k, p2.mu_bar, 0.469)
    assert f2.worst_value == pytest.approx(0.467, abs=1e-3) and f2.feasible
    # A faster circle is infeasible, and the report says when.
    bad = feasibility(Circle(1.5, np.pi / 20), p1.k, p1.mu_bar, 0.7)
    assert not bad.feasible and bad.margin < 0 and 0 <= bad.worst_time <= 40.0


def test_feasibility_rejects_bad_G():
    p = PRESETS["paper-example1"]
    with pytest.raises(ValueError, match="G must lie"):
        feasibility(Circle(), p.k, p.mu_bar, 2.0)


@pytest.mark.parametrize("make", [lambda: Circle(radius=-1.0), lambda: Circle(omega=0.0),
                                  lambda: FigureEight(omega=-1.0), lambda: FigureEight(A=0.0),
                                  lambda: SetPoint((np.nan, 0.0)),
                                  lambda: WaypointPath(speed=0.0)])
def test_invalid_trajectories(make):
    with pytest.raises(ValueError):
        make()


def test_a_waypoint_path_is_refused_when_the_world_is_built():
    """The world's stages evaluate one Lissajous form (circles, figure-eights, set-points): a
    scenario whose vehicle follows a WaypointPath is refused at make, with a clear error, not
    at the first reset."""
    import gymnasium as gym

    import unicycle_env  # noqa: F401
    from unicycle_env import multi_v0
    from unicycle_env.params import PRESETS
    from unicycle_env.scenarios import AgentSpec, Scenario
    from unicycle_env.world import World

    path = WaypointPath(waypoints=((0.0, 0.0), (1.0, 0.5)), speed=0.05)
    agent = AgentSpec(params=PRESETS["irobot-create"], reference=path,
                      initial_state=(-0.2, 0.0, 0.0, 0.0, 0.0), G=0.7)
    sc = Scenario("waypoints", (agent,), arena=3.0)
    for make in (lambda: gym.make("unicycle_env/Tracking-v0", scenario=sc),
                 lambda: multi_v0.parallel_env(scenario=sc), lambda: World(sc, 2)):
        with pytest.raises(ValueError, match="a World runs references that are circles, "
                                             "figure-eights or set-points.*WaypointPath"):
            make()

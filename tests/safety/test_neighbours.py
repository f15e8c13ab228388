"""Theorem M (:mod:`unicycle_env.safety.neighbours`): several entities sensed at once, its
certificate that knows m, and the theorem checked numerically — entities spaced beyond D
never break condition (S), runs that keep (S) have no violation under attack, and where
violations happen (S) broke first."""

import math

import numpy as np
import pytest

from unicycle_env.actions import disc_to_square
from unicycle_env.safety.neighbours import (
    PACKING_RATIO,
    density_report,
    max_sensed,
    neighbour_certificate,
    rule_reach,
    separation,
)
from unicycle_env.scenarios import make_scenario
from unicycle_env.scenarios._common import _IROBOT
from unicycle_env.scenarios.base import AgentSpec, Mover, Obstacle, Scenario
from unicycle_env.sensing import SensingModel
from unicycle_env.trajectories import Lissajous, SetPoint
from unicycle_env.world import World


def _designs(name="crossing", **options):
    return World(make_scenario(name, **options), 1).designs[0]


# --- the formulas and the certificate ---------------------------------------------------------

def test_separation_is_2h_for_equal_designs_under_most_urgent_and_wider_for_the_sums():
    d = _designs()["moving"]
    assert separation(d, d) == pytest.approx(2 * d.h)
    assert separation(d, d, "normalised_sum") == pytest.approx(d.r_bar + d.R + d.Delta)
    assert rule_reach("most_urgent", d) == d.h and rule_reach("saturated_sum", d) == d.R
    with pytest.raises(ValueError, match="rule must be one of"):
        rule_reach("sum", d)


@pytest.mark.parametrize("n", range(1, 8))
def test_max_sensed_is_the_optimal_packing_up_to_seven(n):
    D, Delta = 1.0, 0.0
    # R such that the container holds exactly n circles of radius D/2, then a little less.
    R = 0.5 * D * (PACKING_RATIO[n - 1] - 1.0)
    assert max_sensed(R * (1 + 1e-9), Delta, D) >= n
    if n > 1:  # just below: the next smaller packing (six and seven share a radius)
        fewer = max(k for k in range(1, n) if PACKING_RATIO[k - 1] < PACKING_RATIO[n - 1])
        assert max_sensed(R * (1 - 1e-9), Delta, D) == fewer
    with pytest.raises(ValueError, match="D must be > 0"):
        max_sensed(1.0, 0.0, 0.0)


def test_beyond_seven_the_count_never_claims_more_than_fit():
    """Between the seven-circle packing (ratio 3) and the best eight (3.3047) seven fit, not
    the area bound's ten; beyond, a hexagonal lattice's count, which
    grows with R and stays below the area bound."""
    assert max_sensed(1.1, 0.0, 1.0) == 7
    counts = [max_sensed(R, 0.0, 1.0) for R in np.linspace(1.0, 4.0, 61)]
    assert all(a <= b for a, b in zip(counts, counts[1:], strict=False))
    assert all(c <= (1 + 2 * R) ** 2 for c, R in zip(counts, np.linspace(1.0, 4.0, 61),
                                                       strict=True))


def test_the_certificate_knows_m_and_names_what_would_certify_it():
    designs = _designs()  # crossing: R = 0.75 m, D = 2h ~ 1.19 m, three fit
    fits = max(neighbour_certificate(designs).most_sensed.values())
    assert fits == 3
    for m in (1, 2, 3):
        assert neighbour_certificate(designs, neighbours=m).certified
    cert = neighbour_certificate(designs, neighbours=4)
    assert not cert.certified and cert.conditions["fits"].margin == -1.0
    (hint,) = cert.suggestions
    R_need = float(hint.split("R >= ")[1].split(" m")[0])
    d = designs["moving"]
    assert max_sensed(R_need, d.Delta, separation(d, d)) >= 4 > max_sensed(d.R, d.Delta,
                                                                           separation(d, d))
    # The sums reach R: their spacing is wider and asks for a larger R.
    wide = neighbour_certificate(designs, rule="normalised_sum", neighbours=4)
    D_sum = separation(d, d, "normalised_sum")
    assert D_sum > separation(d, d) and not wide.certified
    R_sum = float(wide.suggestions[0].split("R >= ")[1].split(" m")[0])
    assert R_sum > R_need  # (D grows with R: r̄ + R + Δ)
    assert max_sensed(R_sum, d.Delta, D_sum - d.R + R_sum) >= 4
    six = neighbour_certificate(designs, rule="normalised_sum", neighbours=6)
    assert not any("R >=" in h for h in six.suggestions)  # no R fits six under the sums
    assert neighbour_certificate(designs, rule="normalised_sum", neighbours=1).certified
    with pytest.raises(ValueError, match="neighbours must be a whole number"):
        neighbour_certificate(designs, neighbours=0)


def test_obstacles_closer_than_d_fail_the_layout_with_an_h_that_would_do():
    designs = _designs("clutter")
    d = designs["static"]
    D = separation(d, d)
    ok = neighbour_certificate(designs, obstacles=[(0.0, 0.0), (1.01 * D, 0.0)])
    assert ok.certified and ok.conditions["obstacle_spacing"].margin > 0
    gap = 0.5 * (2 * (d.r + d.Delta) + D)  # a smaller h would do: h > r + Δ is needed
    bad = neighbour_certificate(designs, obstacles=[(0.0, 0.0), (gap, 0.0)])
    assert not bad.certified
    h_max = float(bad.suggestions[0].split("h < ")[1].split(" m")[0])
    assert d.r + d.Delta < h_max <= 0.5 * gap < h_max + 1e-3
    # Closer than 2(r + Δ) no h can do: the hint says to space or merge the discs.
    jam = neighbour_certificate(designs, obstacles=[(0.0, 0.0), (1.9 * (d.r + d.Delta), 0.0)])
    assert not jam.certified and "no h keeps (S)" in jam.suggestions[0]


def test_density_report_of_the_scenarios():
    cross = density_report(make_scenario("crossing", n_agents=4), draws=3)
    assert cross["starts"]["inside"] == 1.0 and cross["goals"]["inside"] == 1.0
    goals = density_report(make_scenario("goals", n_agents=64), draws=2)
    assert goals["obstacles"]["inside"] == 0.0  # GCBF+'s obstacles overlap: outside (S)'s D
    assert goals["starts"]["min"] < goals["starts"]["D"]
    assert set(goals["separation"]) == {"moving/moving", "static/moving", "static/static"}


# --- the theorem, numerically ----------------------------------------------------------------

def _vehicle(R, sensing, start=(0.0, 0.0, 0.0)):
    return AgentSpec(params=_IROBOT, reference=SetPoint((0.0, 0.0)),
                     initial_state=(*start, 0.0, 0.0), G=0.7, R=R, sensing=sensing)


def _cluster(m, factor, rot, R=1.3):
    """m static discs on a regular polygon of side factor·D around the vehicle's goal."""
    agent = _vehicle(R, SensingModel(noise_radius=0.05), start=(-3.0, 0.1, 0.0))
    probe = Scenario("probe", (agent,), (Obstacle((3.0, 3.0)),), duration=60.0, arena=6.0)
    d = World(probe, 1).designs[0]["static"]
    rho = factor * separation(d, d) / (2 * math.sin(math.pi / m))
    discs = tuple(Obstacle((rho * math.cos(rot + 2 * math.pi * k / m),
                            rho * math.sin(rot + 2 * math.pi * k / m))) for k in range(m))
    return Scenario("cluster", (agent,), discs, duration=60.0, arena=6.0)


def _formation(m, factor, rot, R=1.3, delay=0.1, noise=0.03, speed=0.8):
    """m movers in a rigid polygon of side factor·D sweeping at ``speed``·η across a parked
    vehicle."""
    agent = _vehicle(R, SensingModel(noise_radius=noise, delay=delay), start=(0.0, 0.0, rot))
    A, f = 2.5, speed * float(_IROBOT.eta) / 2.5

    def movers(side):
        rho = side / (2 * math.sin(math.pi / m))
        return tuple(Mover(Lissajous(
            center=(rho * math.cos(rot + 0.3 + 2 * math.pi * k / m),
                    rho * math.sin(rot + 0.3 + 2 * math.pi * k / m)),
            amp=(A * math.cos(rot), A * math.sin(rot)), freq=(f, f),
            phase=(math.pi / 2, math.pi / 2))) for k in range(m))

    d = World(Scenario("probe", (agent,), movers=movers(5.0), arena=8.0), 1).designs[0]["moving"]
    return Scenario("formation", (agent,), movers=movers(factor * separation(d, d)),
                    duration=60.0, arena=8.0)


def _attack(scenario, B=8, steps=2000, seed=0, rule="most_urgent", law10=False):
    """B worlds of ``scenario`` under an attacker that pushes toward the nearest entity's true
    centre, or toward the goal, in turns (``law10``: the vehicle holds its set-point by law
    (10) instead): the worst margin [m], the periods flagged outside, the most entities sensed
    at once."""
    w = World(scenario, B, rule=rule)
    rng = np.random.default_rng(seed)
    w.reset(rng)
    switches = w.switches(background=np.full(w.N, law10))
    worst, outside, most = np.inf, 0, 0
    for n in range(steps):
        z = w.front_points()
        rel = w.hist[:, w.ptr][:, None, 1:] - z[:, :, None]  # (B, 1, entities, 2)
        j = np.linalg.norm(rel, axis=-1).argmin(axis=-1)
        toward = np.take_along_axis(rel, j[..., None, None], axis=-2)[..., 0, :]
        goal = (np.arange(B)[:, None, None] % 2 == 1) & ((n // 100) % 2 == 1)
        target = np.where(goal, -z, toward)
        out = w.step(disc_to_square(target / np.maximum(
            np.linalg.norm(target, axis=-1, keepdims=True), 1e-9)), rng, switches=switches)
        worst = min(worst, float(out["margin"].min()))
        outside += int(out["uncertified"].sum())
        most = max(most, int(w.sensed.sum(axis=-1).max()))
    return worst, outside, most


@pytest.mark.parametrize("m", [2, 3, 4])
def test_spaced_static_clusters_keep_condition_s_and_are_never_entered(m):
    for rot in (0.0, 0.7):
        worst, outside, most = _attack(_cluster(m, 1.05, rot), seed=m)
        assert outside == 0 and worst > 0
    assert most == m  # the m discs were sensed at once


@pytest.mark.parametrize("m", [2, 3])
def test_spaced_mover_formations_keep_condition_s_and_are_never_entered(m):
    worst, outside, most = _attack(_formation(m, 1.05, 0.4), seed=10 + m)
    assert outside == 0 and worst > 0 and most == m


def test_a_tight_formation_breaks_condition_s():
    """Below D the spacing lemma gives nothing: a formation at 0.6·D (a larger delay, so that
    the vehicle enters a conflict radius) breaks (S), and the flag says so."""
    outside = sum(_attack(_formation(3, 0.6, rot, delay=0.6, noise=0.0, speed=0.95), B=4,
                          steps=3000, seed=3, law10=True)[1]
                  for rot in np.linspace(0, 2 * np.pi, 4, endpoint=False))
    assert outside > 0


def test_violations_come_after_condition_s_broke():
    """swap N = 16 under normalised_sum collides (documented): every vehicle that enters an
    avoidance region had its flag raised before, at a period at or before the entry."""
    w = World(make_scenario("swap", n_agents=16), 1, rule="normalised_sum")
    rng = np.random.default_rng(0)
    w.reset(rng)
    law10 = w.switches(background=np.ones(w.N, bool))
    first_flag = np.full(w.N, np.inf)
    first_cost = np.full(w.N, np.inf)
    for n in range(3000):
        out = w.step(np.zeros((1, w.N, 2)), rng, switches=law10)
        first_flag = np.where(out["uncertified"][0] & np.isinf(first_flag), n, first_flag)
        first_cost = np.where(out["cost"][0] & np.isinf(first_cost), n, first_cost)
        if out["terminated"].any():
            break
    entered = np.isfinite(first_cost)
    assert entered.any()
    assert np.all(first_flag[entered] <= first_cost[entered])

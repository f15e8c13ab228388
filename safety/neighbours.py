"""A guarantee for several neighbours at once: separated encounters (Theorem M).

Theorems 4.1/4.2 are pairwise. This module states and checks a theorem for a vehicle that
senses any number m of entities at once (other vehicles, movers, obstacles), under each
composition rule of :data:`unicycle_env.safety.avoidance.RULES`, reduces it to Theorems
4.1/4.2 at m = 1, and builds the certificate that knows m (:func:`neighbour_certificate`) and
the scenario's densities against it (:func:`density_report`).

Setting. Vehicle i runs law (9) with (16), its gradient composed by a rule, against entities
e = 1 … m, each with a design (r_e, r̄_e, h_e = r̄_e + Δ_e, R) whose certificate holds at the
control period (:mod:`unicycle_env.safety.design`: (20), (21) and the sampled-data
conditions). Entity e is *critical* while its true distance ‖z_i − z_e^c‖ is at most r̄_e. A
rule's *reach* (:func:`rule_reach`) is the estimated distance within which an entity changes
the composed input while another is critical: h under ``most_urgent`` (outside h, ‖∇V‖ <
mu_bar and the most urgent gradient is the critical one's), R under ``normalised_sum`` and
``saturated_sum`` (every gradient within R turns their sum).

**Theorem M (separated encounters).** Suppose that at every control instant t_n

    (S)  while some entity e is critical, no other entity's estimate lies within the rule's
         reach: ‖z_i(t_n) − z_e^c(t_n)‖ <= r̄_e  ⇒  ‖z_i(t_n) − ẑ_f(t_n)‖ > reach_f ∀ f ≠ e.

Then ‖z_i(t) − z_e^c(t)‖ >= r_e for every entity e and every t >= 0: each pair keeps the
guarantee of Theorem 4.1 (4.2), whatever the number of entities sensed at once.

*Proof sketch.* (a) The speed bound: Lemma 2.2 (under the torque hold, item 2 of
:mod:`~unicycle_env.safety.design`) needs only ‖u‖ <= mu_bar, which every rule keeps.
(b) Fix an entity e. The proof of Theorem 4.1 applies Lemma 4.1 on a window
[t_f − δ, t_f] during which the true distance lies in [r_ε, r̄_e] (e is critical), and
Lemma 4.1 uses one fact about the input there: ``u = u^a = mu_bar ẑ_ie/‖ẑ_ie‖``
(Appendix B). In the window ‖ẑ_ie‖ <= r̄_e + Δ_e = h_e, so ‖∇V_e‖ = mu_bar (the full-strength
branch of (17)). By (S) every other sensed entity f lies beyond the reach: under
``most_urgent`` ‖ẑ_if‖ > h_f, where ‖∇V_f‖ < mu_bar strictly (‖∇V‖ decreases strictly on
(h, R)), so the rule picks ∇V_e; under the sums ‖ẑ_if‖ > R, where ∇V_f = 0, so the sum is
∇V_e (of norm mu_bar: neither clipped nor rescaled). Either way the attenuation ‖g‖/mu_bar = 1
removes u^o and u = −∇V_e = mu_bar ẑ_ie/‖ẑ_ie‖: the pair's law, exactly. (c) The rest of the
proof (the pair's Lyapunov function (22) and its derivative) involves the pair only.
(d) Sampled data: the certificate's sampled (21) reads the window inside r̄_e − Δ_hold with
errors Δ_e + Δ_hold (design item 3); a sample whose period meets that window has the entity
within r̄_e, so (S) at the samples covers it, and the estimate taken there lies within h_e.
At m = 1 (S) holds trivially and the statement is Theorem 4.1/4.2. ∎

What it does not say. When (S) fails — a second entity within the reach while one is
critical — Lemma 4.1's input is lost: under ``most_urgent`` two gradients tie at mu_bar and
the rule follows one of them (the lowest index), under the sums the repulsion turns or cancels.
That is where the measured violations of dense scenes come from
(:data:`~unicycle_env.safety.avoidance.RULES`), and the run-time flag reports it.

**A spacing condition for (S).** If every two entities e ≠ f keep their centres farther apart
than

    D_ef = max(r̄_e + reach_f + Δ_f, r̄_f + reach_e + Δ_e)        (:func:`separation`)

then (S) holds: while e is critical, ‖z_i − z_f^c‖ >= ‖z_e^c − z_f^c‖ − ‖z_i − z_e^c‖ >
reach_f + Δ_f, so ‖ẑ_if‖ > reach_f. For equal designs under ``most_urgent`` D = 2h, the
smallest of the rules (the sums need r̄ + R + Δ). For static obstacles this is a property of
the layout, checked here (:func:`neighbour_certificate`, :func:`density_report`); vehicles and
movers move and no design fixes their spacing, so the world checks (S) itself at every period
(the step's ``uncertified`` flag, :func:`unicycle_env.world.stages.uncertified_periods`, with
the true distances, and the metric ``uncertified_time``).

**How many at once.** Entities sensed at once have centres within R + Δ of z_i; how many of
them fit pairwise farther apart than D, :func:`max_sensed` counts (circles of radius D/2
packed in a circle of radius R + Δ + D/2: the optimal packings for up to seven, a hexagonal
lattice beyond, which never claims more than fit).
``neighbour_certificate(…, neighbours=m)`` certifies m entities sensed at once when the pair
designs are certified and m of them fit at that spacing; otherwise it names the change that
would (the rule, a larger R, a smaller h).

Units: lengths [m]; counts are numbers of entities.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from .avoidance import RULES
from .design import AvoidanceDesign, Condition, agent_designs

if TYPE_CHECKING:
    from unicycle_env.scenarios.base import ScenarioFamily

__all__ = ["PACKING_RATIO", "rule_reach", "separation", "max_sensed", "NeighbourCertificate",
           "neighbour_certificate", "density_report"]

PACKING_RATIO = (1.0, 2.0, 1.0 + 2.0 / math.sqrt(3.0), 1.0 + math.sqrt(2.0),
                 1.0 + math.sqrt(2.0 + 2.0 / math.sqrt(5.0)), 3.0, 3.0)
"""The smallest radius of a circle holding n unit circles, n = 1 … 7 (optimal packings: a pair,
the triangle, the square, the pentagon, the hexagon with and without its centre)."""


def _check_rule(rule: str) -> None:
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


def rule_reach(rule: str, d: AvoidanceDesign) -> float:
    """The rule's reach [m] for an entity met with design d: the estimated distance within which
    it changes the composed input while another entity is critical (h under ``most_urgent``, R
    under the sums; module docstring)."""
    _check_rule(rule)
    return d.h if rule == "most_urgent" else d.R


def separation(a: AvoidanceDesign, b: AvoidanceDesign, rule: str = "most_urgent") -> float:
    """``D = max(r̄_a + reach_b + Δ_b, r̄_b + reach_a + Δ_a)`` [m]: two entities, met with designs
    a and b, whose centres stay farther apart than D never break (S) together (module
    docstring)."""
    return max(a.r_bar + rule_reach(rule, b) + b.Delta, b.r_bar + rule_reach(rule, a) + a.Delta)


def max_sensed(R: float, Delta: float, D: float) -> int:
    """How many entities [-] a vehicle can sense at once with centres pairwise farther apart than
    ``D`` [m]: centres within ``R + Δ`` [m] of the front point, so circles of radius D/2 inside
    one of radius ``R + Δ + D/2``. Exact up to seven (:data:`PACKING_RATIO`); beyond, the count
    of a hexagonal lattice of spacing D inside that radius, a packing that exists, so the
    count never claims more than fit (the best packings can hold more)."""
    if not D > 0:
        raise ValueError(f"D must be > 0 [m], got {D!r}")
    q = 1.0 + 2.0 * (R + Delta) / D  # the container's radius in circle radii
    n = max(1, sum(1 for ratio in PACKING_RATIO if ratio < q))  # (one always fits)
    if n < len(PACKING_RATIO):
        return n
    return max(n, _lattice_count((R + Delta) / D))


def _lattice_count(rho: float) -> int:
    """Points of the hexagonal lattice of unit spacing (scaled up by 1e-9, so that neighbours
    are farther apart than 1) within ``rho``, centred on a lattice point and on a triangle's
    centre, whichever holds more."""
    s = 1.0 + 1e-9
    k = int(math.ceil(rho / s)) + 2
    i, j = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1))
    x = s * (i + 0.5 * j)
    y = s * (math.sqrt(3.0) / 2.0) * j
    best = 0
    for cx, cy in ((0.0, 0.0), (0.5 * s, s * math.sqrt(3.0) / 6.0)):
        best = max(best, int(np.count_nonzero(np.hypot(x - cx, y - cy) <= rho)))
    return best


@dataclasses.dataclass(frozen=True)
class NeighbourCertificate:
    """Which conditions of Theorem M hold for one vehicle (:func:`neighbour_certificate`).

    Attributes:
        rule: the composition rule; neighbours: the number m of entities sensed at once it was
            asked for (None: not asked).
        separation: ``"static/static"``, ``"static/moving"``, ``"moving/moving"`` -> D [m]
            between the two kinds' entities (the kinds the vehicle has designs for).
        most_sensed: per pair of kinds, the most entities that fit within R at that spacing.
        conditions: name -> :class:`~unicycle_env.safety.design.Condition`.
        suggestions: changes that would certify an uncertified case.
    """

    rule: str
    neighbours: int | None
    separation: dict
    most_sensed: dict
    conditions: dict
    suggestions: tuple = ()

    @property
    def certified(self) -> bool:
        """True when every required condition holds."""
        return all(c.holds for c in self.conditions.values() if c.required)

    def to_dict(self) -> dict:
        """The certificate as a plain dict."""
        return {"certified": self.certified, "rule": self.rule, "neighbours": self.neighbours,
                "separation": dict(self.separation), "most_sensed": dict(self.most_sensed),
                "conditions": {n: c.to_dict() for n, c in self.conditions.items()},
                "suggestions": list(self.suggestions)}


def _pairs(designs: Mapping[str, AvoidanceDesign]) -> dict[str, tuple]:
    kinds = sorted(designs)  # "moving" < "static"
    return {f"{a}/{b}" if a > b else f"{b}/{a}": (designs[a], designs[b])
            for a, b in itertools.combinations_with_replacement(kinds, 2)}


def neighbour_certificate(designs: Mapping[str, AvoidanceDesign], rule: str = "most_urgent",
                          neighbours: int | None = None,
                          obstacles: Sequence[tuple[float, float]] = ()) -> NeighbourCertificate:
    """Theorem M's certificate for a vehicle with ``designs`` (kind -> design, as
    :func:`~unicycle_env.safety.design.agent_designs` gives them).

    Args:
        designs: the vehicle's designs by kind of entity (``"static"``, ``"moving"``).
        rule: the composition rule (:data:`~unicycle_env.safety.avoidance.RULES`).
        neighbours: m, the number of entities sensed at once to certify (None: any number
            that the spacing allows; m = 1 is Theorems 4.1/4.2 alone).
        obstacles: centres [m] of the scene's static obstacles, whose spacing is checked
            against D (``static/static``).

    Raises:
        ValueError: an unknown rule, no designs, or m < 1.
    """
    _check_rule(rule)
    if not designs:
        raise ValueError("designs must hold at least one design (kind -> AvoidanceDesign)")
    if neighbours is not None and (isinstance(neighbours, bool) or int(neighbours) != neighbours
                                   or neighbours < 1):
        raise ValueError(f"neighbours must be a whole number >= 1, got {neighbours!r}")
    pairs = _pairs(designs)
    sep = {k: separation(a, b, rule) for k, (a, b) in pairs.items()}
    most = {k: max_sensed(max(a.R, b.R), max(a.Delta, b.Delta), sep[k])
            for k, (a, b) in pairs.items()}
    m = neighbours
    cond: dict[str, Condition] = {}
    bad = [k for k, d in designs.items() if not d.certificate.certified]
    cond["pair_designs"] = Condition(not bad, 0.0 if not bad else -1.0,
                                     "Theorems 4.1/4.2 for every kind of entity"
                                     + (f" (fails: {', '.join(bad)})" if bad else ""))
    suggestions: list[str] = []
    if m is not None and m > 1:
        fit = max(most.values())
        best = max(most, key=lambda k: most[k])
        cond["fits"] = Condition(m <= fit, float(fit - m),
                                 f"{m} entities sensed at once, pairwise farther apart than D "
                                 f"({best}: D = {sep[best]:.4g} m, at most {fit} fit)")
        if m > fit:
            a, b = pairs[best]
            R_need = _radius_for(m, sep[best], max(a.R, b.R), max(a.Delta, b.Delta), rule)
            if math.isfinite(R_need):
                suggestions.append(f"R >= {_round4(R_need, up=True):.4g} m (now "
                                   f"{max(a.R, b.R):.4g} m) would let "
                                   f"{m} entities pairwise farther apart than D be sensed at "
                                   "once")
            if rule != "most_urgent" and neighbour_certificate(designs, "most_urgent",
                                                               m).certified:
                suggestions.append("rule most_urgent: its reach is h, not R, so its spacing "
                                   "D is smaller and m entities fit")
    if len(obstacles) >= 2 and "static" in designs:
        c = np.asarray(obstacles, dtype=float)
        gaps = np.linalg.norm(c[:, None] - c[None], axis=-1)[np.triu_indices(len(c), 1)]
        gap, D = float(gaps.min()), sep["static/static"]
        cond["obstacle_spacing"] = Condition(gap > D, gap - D,
                                             f"closest obstacle centres {gap:.4g} m apart, "
                                             f"D = {D:.4g} m ((S) for every pair)")
        if gap <= D:
            if rule != "most_urgent":
                suggestions.append("rule most_urgent: its reach is h, not R, so its spacing D "
                                   "is the smallest")
            elif 0.5 * gap > (d := designs["static"]).r + d.Delta:  # equal designs: D = 2h
                suggestions.append(f"h < {_round4(0.5 * gap, up=False):.4g} m (now "
                                   f"{d.h:.4g} m: a smaller theta or eps, or a smaller Delta), "
                                   f"or obstacles farther apart than {D:.4g} m")
            else:  # h = r̄ + Δ > r + Δ: no design of this r and Δ spaces them
                suggestions.append(f"obstacles farther apart than {D:.4g} m: closer than "
                                   f"2(r + Delta) = {2 * (d.r + d.Delta):.4g} m no h keeps "
                                   "(S) (merge such discs into one, or space them)")
    return NeighbourCertificate(rule, None if m is None else int(m), sep, most, cond,
                                tuple(suggestions))


def _round4(x: float, up: bool) -> float:
    """``x`` rounded up (or down) to four significant digits: a printed bound that holds."""
    step = 10.0 ** (math.floor(math.log10(abs(x))) - 3) if x else 1.0
    return (math.ceil(x / step) if up else math.floor(x / step)) * step


def _radius_for(m: int, D: float, R: float, Delta: float, rule: str) -> float:
    """The smallest detection radius [m] at which :func:`max_sensed` counts m entities pairwise
    farther apart than D, inf when none does. Under ``most_urgent`` D does not depend on R;
    under the sums D = r̄ + R + Δ grows with it, the ratio ``1 + 2(R + Δ)/D`` stays below 3,
    and at most five ever fit. By bisection on the count, which grows with R."""
    grows = rule != "most_urgent"
    base = D - (R + Delta) if grows else D  # r̄ under the sums: D = r̄ + (R + Δ)

    def fits(radius: float) -> bool:
        return max_sensed(radius, Delta, base + radius + Delta if grows else D) >= m

    hi = max(R, D)
    for _ in range(64):  # grow the bracket (the sums: up to a radius where they never fit)
        if fits(hi):
            break
        hi *= 2.0
    else:
        return math.inf
    lo = 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return hi


def _within(a: np.ndarray, b: np.ndarray, radius: float) -> list[np.ndarray]:
    """For each point of ``a`` ``(n, 2)``, the distances [m] to the points of ``b`` ``(p, 2)``
    within ``radius`` [m] (itself included), found on a grid of cells of that side."""
    cells: dict[tuple[int, int], list[int]] = {}
    for j, key in enumerate(map(tuple, np.floor(b / radius).astype(np.int64).tolist())):
        cells.setdefault(key, []).append(j)
    out = []
    for i, (cx, cy) in enumerate(np.floor(a / radius).astype(np.int64).tolist()):
        near = [j for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                for j in cells.get((cx + dx, cy + dy), ())]
        d = np.linalg.norm(b[near] - a[i], axis=-1) if near else np.zeros(0)
        out.append(d[d <= radius])
    return out


def _min_gap(points: np.ndarray, cap: float) -> float:
    """Smallest distance [m] between two of ``points`` ``(n, 2)`` when below ``cap`` [m], else
    inf (and for fewer than two points)."""
    if len(points) < 2:
        return math.inf
    gaps = [d[d > 0] for d in _within(points, points, cap)]
    return min((float(g.min()) for g in gaps if g.size), default=math.inf)


def density_report(family: ScenarioFamily, rule: str = "most_urgent", control_dt: float = 0.02,
                   draws: int = 20, seed: int = 0) -> dict[str, Any]:
    """Whether a scenario's densities stay inside Theorem M's spacing, over ``draws`` draws.

    Per draw: the closest obstacle centres, the closest vehicle starts, the closest goals (the
    references at the episode's end; pairs farther apart than twice the largest D count as
    apart), each against the separation D of its kinds (vehicle 0's
    designs: identical vehicles share them), and the most other entities within R of a vehicle
    at the start and at the goals. The starts and the goals are where the vehicles stay longest;
    in between the run-time flag measures it (``uncertified_time``).

    Returns a dict: ``rule``, ``separation`` (kind pair -> D [m]), ``most_sensed``, and per
    check ``{"min": [m] over the draws, "D": [m], "inside": share of draws above D}``, and
    ``"crowd"`` ``{"start", "goal"}``: the largest number of entities within R of a vehicle;
    a check with no pair closer than twice the largest D reports ``min`` None.
    """
    if int(draws) != draws or draws < 1:
        raise ValueError(f"draws must be a whole number >= 1, got {draws!r}")
    rng = np.random.default_rng(seed)
    cert = None
    checks: dict[str, list[float]] = {"obstacles": [], "starts": [], "goals": []}
    crowd = {"start": 0, "goal": 0}
    for _ in range(int(draws)):
        sc = family.sample(rng)
        if cert is None:
            cert = neighbour_certificate(agent_designs(sc, control_dt)[0], rule)
        obst = np.array([o.center for o in sc.obstacles], dtype=float).reshape(-1, 2)
        starts = np.array([_front(a) for a in sc.agents], dtype=float).reshape(-1, 2)
        goals = np.array([np.asarray(a.reference(np.array([sc.duration]))[0], float).reshape(2)
                          for a in sc.agents]).reshape(-1, 2)
        cap = 2.0 * max(cert.separation.values())  # (closer pairs are found exactly)
        checks["obstacles"].append(_min_gap(obst, cap))
        checks["starts"].append(_min_gap(starts, cap))
        checks["goals"].append(_min_gap(goals, cap))
        R = float(sc.agents[0].R)
        for key, pts in (("start", starts), ("goal", goals)):
            everything = np.concatenate([pts, obst])
            if len(everything) > 1:
                crowd[key] = max(crowd[key], _crowd(pts, everything, R))
    assert cert is not None
    kinds = {"obstacles": "static/static", "starts": "moving/moving", "goals": "moving/moving"}
    out: dict[str, Any] = {"rule": rule, "separation": cert.separation,
                           "most_sensed": cert.most_sensed, "crowd": crowd}
    for key, values in checks.items():
        D = cert.separation.get(kinds[key])
        if D is None:
            continue
        closest = min(values)
        out[key] = {"min": closest if math.isfinite(closest) else None, "D": D,
                    "inside": sum(v > D for v in values) / len(values)}
    return out


def _front(spec: Any) -> tuple[float, float]:
    x, y, phi = spec.initial_state[:3]
    L = float(spec.params.L)
    return x + L * math.cos(phi), y + L * math.sin(phi)


def _crowd(points: np.ndarray, entities: np.ndarray, R: float) -> int:
    """The most entities within R [m] of one of ``points`` (itself excluded)."""
    return max((int((d > 0).sum()) for d in _within(points, entities, R)), default=0)

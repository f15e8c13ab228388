"""Deadlock detection and resolution in the nominal layer, above any safety filter.

Theorems 4.1 and 4.2 hold for *any* nominal input with ``‖u^o‖ <= mu_bar`` (Theorem 5.1's
hypothesis), so liveness can be added above the shield without touching its guarantee: the
filter, its design and its certificate are unchanged. Remark 4.4 names what goes wrong
without it: symmetric potential-field deadlocks, where the repulsion of (16) cancels the
tracking input and the vehicles stand still (a head-on swap, N vehicles meeting at a centre).

The rule (a consistent right-hand rule, the roundabout of "Merry-Go-Round" and of Grover, Liu &
Sycara, "Deadlock analysis and resolution for multi-robot systems"), from the observation row
alone (what the vehicle senses and its constants; :mod:`unicycle_env.world.observations`):

1. **Progress** toward the reference ``p = −d‖z̃‖/dt = −z̃·(ż − ż^d)/‖z̃‖`` [m/s], smoothed by
   a first-order filter of time constant ``window`` (the bouncing of delayed sensing, Section
   7.4, makes the raw rate oscillate): ``p̄ ← p̄ + (dt/window)(p − p̄)``, ``p̄ = 0`` at the start.
2. **Stall**: the vehicle is *blocked* when an entity is sensed (the nearest estimate, within
   ``conflict_radius`` if given: the paper's law acts only then), it is farther than
   ``tolerance`` from its reference and ``p̄ < progress·η``, with ``η = mu_bar/k`` the bound of
   the front point's speed under law (10) (both constants are in the observation). Blocked
   for ``window`` seconds without a break is a stall. The shield's activity is not part of
   the observation; an entity sensed is its proxy (law (16) acts on every sensed estimate
   within R).
3. **Resolution**: from a stall on, for at least ``hold`` seconds (and as long as the stall
   lasts), the nominal input gets a tangential component, ``u' = Π(u^o + gain·mu_bar·t̂)``:
   ``t̂`` is the unit vector toward the reference, ``−z̃/‖z̃‖``, turned by −90° (``side="right"``: the
   vehicle veers right, so two vehicles meeting head-on pass each other, and N vehicles meeting
   at a centre circle it counter-clockwise — a roundabout) or +90° (``"left"``), or, with
   ``about="nearest"``, the unit vector toward the nearest sensed estimate ẑ_e turned the same
   way (pass with the entity on the left); Π is the projection onto ``‖u‖ <= mu_bar``. So
   ``‖u'‖ <= mu_bar`` always: the shield's hypothesis. The component must act before the
   vehicles are deep in each other's conflict regions: inside ``h`` law (16) is ``mu_bar ẑ/s``
   whatever u^o is (the attenuation ``1 − ‖∇V‖/mu_bar`` is 0 there), so a nominal-layer rule
   can only steer in the annulus ``h < ‖z_i − ẑ_e‖ < R``; hence the short window and a
   progress threshold at half the free speed. ``gain = 2`` turns a full-size u^o by 63°.

Where the rule does not act the base policy's action is returned bit for bit.

**The detour rule** (``rule="detour"``): the tangential rule above stalls a vehicle in front of
a static obstacle or a cluster of them (the direction to the reference turned by 90° points
into the cluster again on its far side), and at density a vehicle meets many. The detour rule
instead moves the reference the base policy sees — the tracking error z̃ turned by an angle ψ,
``z̃' = Rot(ψ) z̃`` (its norm kept, so law (10) keeps its approach speed) — from the observation
row alone. Two modes per row (a bug algorithm, Lumelsky & Stepanov's, with the gap choice of
TangentBug):

1. **Go** (the start): ψ is the heading nearest the direction to the reference whose segment
   of length ‖z̃‖ passes every sensed estimate at its ``clearance`` (static, moving) [m]:
   each estimate at distance s blocks the headings within ``asin(c/s)`` of its direction
   (fewer when it lies beyond the reference; an estimate nearer than c blocks the half-plane
   toward it), and the candidates are the reference's direction and the edges of the blocked
   intervals, the cheapest free one taken: its angle [rad], less ``bias`` for a right turn,
   plus ``hysteresis`` for turning to the other side than the last detour. ψ = 0 when nothing
   blocks (law (10) unchanged) and when every candidate is blocked.
2. **Follow**: a stall as in steps 1–2 above (smoothed progress below ``progress·η`` for
   ``window`` seconds while something is sensed and the vehicle is farther than
   ``tolerance``) starts following the boundary of the nearest sensed estimate: the heading is
   its tangent, plus ``follow_gain·(s − c)/c`` of the unit vector toward it (held at the
   clearance), with the estimate kept on one side: a vehicle always on the left (the
   right-hand rule of the tangential rule, so vehicles meeting at a centre circle it the same
   way), an obstacle on the side the go mode was turning to. Following ends (go again):

   - when the vehicle is ``leave`` [m] nearer the reference than where it started following
     and the segment to the reference is free (the bug algorithm's leave test: a follower
     does not leave a static obstacle where it would meet it again);
   - with ``leave_vehicles=True`` (a setting for open scenes; off by default), when the
     vehicle followed (an estimate of the moving kind: a vehicle or a scripted mover) is the
     only estimate sensed and the segment is free (it needs two neighbour slots or more in
     the observation to tell; one is refused): a vehicle moves
     on, and the progress test only carries the follower around it and away from its goal
     (the loops that make ``crossing`` N = 8 arrive in 84–90 % of 100 episodes; with it
     100 %). At density it costs safety: leaving sooner sends vehicles back into the crowd,
     where the composition of several neighbours fails more often (``goals`` N = 128:
     31 % of the episodes with a violation against 16 %; the liveness page of the docs);
   - when nothing is sensed;
   - when its time is spent: ``follow_time`` [s] of following a static obstacle, or of
     following a vehicle, the two spent in proportion (each control period takes ``dt`` of
     the kind the nearest estimate is then). The default gives both kinds 15 s. A shorter
     time for vehicles (``(15, 2)``) also ends those loops, at the same kind of cost at
     density (the liveness page of the docs).

Parameters of the detour rule (defaults for the paper's iRobot Create with R = 0.75 m; the
clearances lie between the conflict radius h of each kind and R, :data:`DETOUR_DEFAULTS`):

==================  ============  =====  ================================================
parameter           default       unit   meaning
==================  ============  =====  ================================================
``window``          1.0           s      stall time before following; progress filter
``progress``        0.25          -      share of η = mu_bar/k below which p̄ is blocked
``clearance``       (0.62, 0.64)  m      distance kept from (static, moving) estimates
``bias``            0.2           rad    preference for right turns in the go mode
``hysteresis``      0.3           rad    cost of turning to the other side than the last
``leave``           0.2           m      progress on the reference before following ends
``follow_gain``     2.0           -      pull toward the clearance while following
``follow_time``     (15.0, 15.0)  s      longest following of (a static, a moving) estimate
``leave_vehicles``  False         -      leave a lone followed vehicle once the way is free
==================  ============  =====  ================================================

The other parameters (``tolerance``, ``control_dt``) are shared; ``hold``, ``gain``,
``conflict_radius``, ``side`` and ``about`` are the tangential rule's. Measured (not
guaranteed: several neighbours at once are outside the theorems) on ``goals``, ``swap`` and
``crossing`` in the docs' liveness page.

Parameters (defaults for the paper's iRobot Create, η = mu_bar/k = 0.19 m/s):

==================  =========  =====  ===================================================
parameter           default    unit   meaning
==================  =========  =====  ===================================================
``window``          0.5        s      stall time before resolving; time constant of p̄
``hold``            2.0        s      least time the tangential component stays on
``progress``        0.5        -      share of η = mu_bar/k below which p̄ is blocked
``tolerance``       0.1        m      tracking error below which a vehicle never stalls
``gain``            2.0        -      tangential component as a share of mu_bar
``conflict_radius`` None       m      nearest estimate within it makes a conflict (None: any)
``side``            "right"    -      "right" or "left"
``about``           "goal"     -      turn the direction to the reference, or ``"nearest"``
``control_dt``      0.02       s      the period between calls (the env's control period)
==================  =========  =====  ===================================================

State. The tangential rule keeps three numbers per observation row (p̄, the blocked time, the
remaining hold time), the detour rule seven (:data:`DETOUR_STATE`).
:meth:`ResolvingPolicy.predict` follows SB3's recurrent convention: it returns the state,
takes it back with ``state=``, and ``episode_start`` (True rows) clears it. Called without
``state`` in every call it keeps the state on the object (a call with ``state`` forgets it,
so a new episode started with ``state=None`` starts afresh) — per agent name for PettingZoo's
dicts, otherwise for one stream of calls of the same rows (a ``gym`` loop; in an AEC loop
keep one state per agent: ``actions[a], states[a] = policy.predict(obs, states.get(a))``);
:meth:`ResolvingPolicy.reset` clears that memory between episodes. ``control_dt`` must be the
env's control period (the CLIs pass theirs).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.world.consts import OBS

if TYPE_CHECKING:
    from unicycle_env.params import VehicleParams

    from .base import Policy

__all__ = ["RESOLVE_DEFAULTS", "DETOUR_DEFAULTS", "DETOUR_STATE", "SIDES", "ABOUT", "RULES",
           "progress_rate", "tangent", "resolved_input", "stall_update", "rotate_error",
           "segment_blocked", "gap_heading", "follow_heading", "ResolvingPolicy"]

SIDES = ("right", "left")
ABOUT = ("goal", "nearest")
RULES = ("tangent", "detour", "navigate")
"""The rules: the tangential component at a stall, the detour (module docstring), or the detour
toward a carrot on the static map (:mod:`.navigate`)."""
RESOLVE_DEFAULTS = {"window": 0.5, "hold": 2.0, "progress": 0.5, "tolerance": 0.1,
                    "gain": 2.0, "conflict_radius": None, "side": "right",
                    "control_dt": 0.02, "about": "goal"}
"""The rule's parameters and their defaults (module docstring)."""

DETOUR_DEFAULTS = {"window": 1.0, "progress": 0.25, "clearance": (0.62, 0.64), "bias": 0.2,
                   "hysteresis": 0.3, "leave": 0.2, "follow_gain": 2.0,
                   "follow_time": (15.0, 15.0), "leave_vehicles": False}
"""The detour rule's parameters and their defaults (module docstring; ``window`` and
``progress`` replace the tangential rule's defaults)."""

DETOUR_STATE = ("progress", "blocked", "mode", "side", "start", "follow", "last")
"""The detour rule's state per row: p̄ [m/s], the blocked time [s], the mode (0 go, 1
follow), the side of the followed estimate (+1 on the right, −1 on the left), ‖z̃‖ where the
following started [m], the time followed [s] (counted in the static kind's seconds: a
period following a vehicle counts ``follow_time[0]/follow_time[1]`` periods), the side of the
last detour (0: none)."""

_TINY = np.finfo(float).tiny
_FIRST = OBS["neighbours"]  # index of the first neighbour slot of the observation row
_SLOT = 4  # entries per neighbour slot (dx, dy, present, moving)
_STATE = ("progress", "blocked", "hold")
_EDGE = 1e-3  # [rad] a candidate heading just outside its blocked interval


def progress_rate(err: np.ndarray, vel: np.ndarray, ref_vel: np.ndarray) -> np.ndarray:
    """``−d‖z̃‖/dt = −z̃·(ż − ż^d)/‖z̃‖`` [m/s], ``(...)`` from ``(..., 2)`` tracking error [m],
    front-point velocity and reference velocity [m/s] (0 at z̃ = 0)."""
    err = np.asarray(err, dtype=float)
    rate = np.asarray(vel, dtype=float) - np.asarray(ref_vel, dtype=float)
    n = np.sqrt(err[..., 0] ** 2 + err[..., 1] ** 2)
    return -(err[..., 0] * rate[..., 0] + err[..., 1] * rate[..., 1]) / np.maximum(n, _TINY)


def tangent(rel: ArrayLike, side: str = "right") -> np.ndarray:
    """Unit vector ``(..., 2)`` of ``rel = ẑ_e − z`` turned by −90° (``"right"``: pass with the
    entity on the left) or +90° (``"left"``); 0 where ``rel`` is 0."""
    rel = np.asarray(rel, dtype=float)
    n = np.maximum(np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2), _TINY)[..., None]
    t = np.stack([rel[..., 1], -rel[..., 0]], axis=-1) / n
    return t if side == "right" else -t


def resolved_input(u: ArrayLike, rel: ArrayLike, mu_bar: ArrayLike, gain: float,
                   side: str = "right") -> np.ndarray:
    """The resolved nominal input ``Π(u + gain·mu_bar·t̂)`` [m/s^2] ``(..., 2)``: ``t̂`` of
    :func:`tangent` around the estimate at ``rel`` [m], Π onto ``‖u‖ <= mu_bar`` [m/s^2]."""
    from unicycle_env.safety.avoidance import clip_to_disc

    mu = np.asarray(mu_bar, dtype=float)
    return clip_to_disc(np.asarray(u, dtype=float) + gain * mu[..., None] * tangent(rel, side),
                        mu)


def stall_update(state: dict, progress: np.ndarray, blocked_now: np.ndarray, *, dt: float,
                 window: float, hold: float, progress_speed: float | np.ndarray) -> np.ndarray:
    """Advance the rule's state by one period ``dt`` [s] (in place) and return ``(...)`` bool:
    resolve on this period. ``progress`` is the rate of :func:`progress_rate` [m/s];
    ``blocked_now`` the conflict-and-far condition; the smoothed progress must also be below
    ``progress_speed`` [m/s] (module docstring, steps 1–3)."""
    state["progress"], state["blocked"], stalled = _stall(
        state["progress"], state["blocked"], progress, blocked_now, dt=dt, window=window,
        progress_speed=progress_speed)
    state["hold"] = np.where(stalled, hold, np.maximum(state["hold"] - dt, 0.0))
    return state["hold"] > 0.0


def _stall(smoothed: np.ndarray, blocked: np.ndarray, progress: np.ndarray,
           blocked_now: np.ndarray, *, dt: float, window: float,
           progress_speed: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps 1–2 of both rules: ``(p̄, blocked time, stalled)`` one period ``dt`` [s] on from
    the smoothed progress ``smoothed`` [m/s] and the ``blocked`` time [s]."""
    smoothed = smoothed + (dt / window) * (progress - smoothed)
    blocked = np.where(blocked_now & (smoothed < progress_speed), blocked + dt, 0.0)
    return smoothed, blocked, blocked >= window - 1e-9


def rotate_error(err: ArrayLike, psi: ArrayLike) -> np.ndarray:
    """``Rot(ψ) z̃`` ``(..., 2)``: the tracking error [m] turned counter-clockwise by ``psi``
    [rad], so the reference it points from is seen ψ to the left of where it is."""
    err, psi = np.asarray(err, dtype=float), np.asarray(psi, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([c * err[..., 0] - s * err[..., 1], s * err[..., 0] + c * err[..., 1]], -1)


def segment_blocked(qx: np.ndarray, qy: np.ndarray, ex: np.ndarray, ey: np.ndarray,
                    length: np.ndarray, clearance: np.ndarray) -> np.ndarray:
    """Whether the segment from the origin along the unit vector ``(ex, ey)`` for ``length``
    [m] passes within ``clearance`` [m] of the point ``(qx, qy)`` [m] (all broadcast); a point
    nearer than its clearance blocks only the headings toward it (``q·e > 0``)."""
    dot = qx * ex + qy * ey
    t = np.clip(dot, 0.0, length)
    near = (qx - t * ex) ** 2 + (qy - t * ey) ** 2 < clearance * clearance
    return np.where(qx * qx + qy * qy < clearance * clearance, dot > 0.0, near)


def _slots(obs: np.ndarray, clearance: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """``(qx, qy, present, moving, c)`` ``(R, K)`` of observation rows ``(R, D)``."""
    k = (obs.shape[-1] - _FIRST) // _SLOT
    nb = obs[:, _FIRST:_FIRST + _SLOT * k].reshape(len(obs), k, _SLOT)
    present, moving = nb[..., 2] > 0.5, nb[..., 3] > 0.5
    return (nb[..., 0], nb[..., 1], present, moving,
            np.where(moving, clearance[1], clearance[0]))


def gap_heading(err: np.ndarray, obs: np.ndarray, clearance: tuple[float, float], bias: float,
                hysteresis: float, last: np.ndarray) -> np.ndarray:
    """The go mode's ψ [rad] ``(R,)`` for tracking errors ``(R, 2)`` [m] and observation rows
    ``(R, D)`` (module docstring, *the detour rule*, step 1); ``last`` ``(R,)`` the side of the
    last detour (+1 left, −1 right, 0 none)."""
    return _gap(err, _slots(obs, clearance), bias, hysteresis, last)


def _gap(err: np.ndarray, slots: tuple[np.ndarray, ...], bias: float, hysteresis: float,
         last: np.ndarray) -> np.ndarray:
    qx, qy, present, _, c = slots
    L = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2)[:, None]
    gx, gy = -err[:, 0:1] / np.maximum(L, _TINY), -err[:, 1:2] / np.maximum(L, _TINY)
    s = np.sqrt(qx * qx + qy * qy)
    phi = _signed_angle(gx, gy, qx, qy)  # [rad] from the reference's direction
    tangent_ = np.arcsin(np.clip(c / np.maximum(s, _TINY), 0.0, 1.0))
    cos_end = (L * L + s * s - c * c) / np.maximum(2.0 * L * s, 1e-12)  # reference nearer
    beyond = np.arccos(np.clip(cos_end, -1.0, 1.0))
    alpha = np.where(L * L >= s * s - c * c, tangent_, np.where(cos_end >= 1.0, 0.0, beyond))
    alpha = np.where(s <= c, 0.5 * np.pi, alpha)
    alpha = np.where(present & (s - c < L), alpha, -1.0)  # −1: blocks nothing
    # A row whose estimates block nothing has one candidate, ψ = 0, and it is free: only the
    # other rows are searched.
    psi_all = np.zeros(len(L))
    rows = np.nonzero((alpha >= 0.0).any(axis=1))[0]
    if len(rows) < len(L):
        if not len(rows):
            return psi_all
        L, phi, alpha, last = L[rows], phi[rows], alpha[rows], last[rows]
    cand = np.concatenate([np.zeros_like(L), phi + alpha + _EDGE, phi - alpha - _EDGE], axis=1)
    cand = (cand + np.pi) % (2.0 * np.pi) - np.pi
    valid = np.concatenate([np.ones_like(L, dtype=bool), alpha >= 0, alpha >= 0], axis=1)
    off = (cand[:, :, None] - phi[:, None, :] + np.pi) % (2.0 * np.pi) - np.pi
    free = valid & ~(np.abs(off) < alpha[:, None, :]).any(-1)
    other = (np.sign(cand) != last[:, None]) & (last[:, None] != 0) & (cand != 0)
    cost = np.abs(cand) - bias * (cand < 0) + hysteresis * other
    cost = np.where(free, cost, np.inf)
    j = np.argmin(cost, axis=1)
    psi = np.take_along_axis(cand, j[:, None], 1)[:, 0]
    psi_all[rows] = np.where(np.isfinite(cost.min(axis=1)), psi, 0.0)
    return psi_all


def follow_heading(err: np.ndarray, obs: np.ndarray, clearance: tuple[float, float],
                   side: np.ndarray, gain: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The follow mode's ``(ψ, nearest is moving, anything sensed)`` ``(R,)``: the tangent of
    the nearest sensed estimate with it on the right (``side`` +1) or left (−1), plus ``gain·
    (s − c)/c`` of the unit vector toward it, as an angle [rad] from the reference's direction
    (module docstring, *the detour rule*, step 2)."""
    near = _nearest(_slots(obs, clearance))
    return _follow(err, near, side, gain), near[4], near[5]


def _nearest(slots: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """``(ux, uy, s, c, moving, sensed)`` ``(R,)`` of each row's nearest sensed estimate: unit
    vector toward it, distance [m] (1 where nothing is sensed), clearance [m], kind."""
    qx, qy, present, moving, c = slots
    s = np.where(present, np.sqrt(qx * qx + qy * qy), np.inf)
    pick = np.arange(len(s)), np.argmin(s, axis=1)
    sensed = np.isfinite(s[pick])
    sn = np.where(sensed, s[pick], 1.0)
    ux, uy = np.where(sensed, qx[pick], 1.0) / sn, np.where(sensed, qy[pick], 0.0) / sn
    return ux, uy, sn, c[pick], moving[pick] & sensed, sensed


def _follow(err: np.ndarray, near: tuple[np.ndarray, ...], side: np.ndarray,
            gain: float) -> np.ndarray:
    ux, uy, sn, cn = near[:4]
    pull = gain * (sn - cn) / cn
    hx, hy = -uy * side + pull * ux, ux * side + pull * uy
    return _signed_angle(-err[:, 0], -err[:, 1], hx, hy)


def _blocked_to_reference(err: np.ndarray, slots: tuple[np.ndarray, ...]) -> np.ndarray:
    """``(R,)`` some sensed estimate blocks the segment to the reference (at its clearance)."""
    qx, qy, present, _, c = slots
    L = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2)[:, None]
    ex, ey = -err[:, 0:1] / np.maximum(L, _TINY), -err[:, 1:2] / np.maximum(L, _TINY)
    return (present & segment_blocked(qx, qy, ex, ey, L, c)).any(axis=1)


def _signed_angle(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray,
                  by: np.ndarray) -> np.ndarray:
    """The signed angle [rad] that turns direction ``(ax, ay)`` to ``(bx, by)`` (broadcast)."""
    return np.arctan2(ax * by - ay * bx, ax * bx + ay * by)


def _angle_from(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(R,)`` the signed angle [rad] that turns direction ``a`` ``(R, 2)`` to ``b``; 0 where
    they agree to 1e-12 rad (so a row toward its reference keeps law (10) bit for bit)."""
    psi = _signed_angle(a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    return np.where(np.abs(psi) < 1e-12, 0.0, psi)


def _navigation(rule: str, given: Mapping[str, Any] | None) -> dict[str, Any]:
    """The navigation rule's parameters (:data:`.navigate.NAVIGATE_DEFAULTS` and ``given``)."""
    from .navigate import MAX_CELL, MAX_LOOK, MIN_CELL, NAVIGATE_DEFAULTS

    if given is None:
        given = {}
    if not isinstance(given, Mapping):
        raise ValueError(f"navigation must be a dict of {sorted(NAVIGATE_DEFAULTS)}, got "
                         f"{type(given).__name__}")
    if given and rule != "navigate":
        raise ValueError(f"navigation is the navigate rule's; rule is {rule!r}")
    unknown = sorted(map(str, set(given) - set(NAVIGATE_DEFAULTS)))
    if unknown:
        raise ValueError(f"navigation has unknown parameters {unknown}; known: "
                         f"{sorted(NAVIGATE_DEFAULTS)}")
    out = {**NAVIGATE_DEFAULTS, **given}
    for k in ("cell", "margin", "plan_clearance", "goal_radius", "near"):
        out[k] = _check(f"navigation[{k!r}]", out[k], positive=k != "near")
    for k in ("wall", "goal_cost"):
        out[k] = _check(f"navigation[{k!r}]", out[k], positive=False)
    look = out["look"]
    if (isinstance(look, bool) or not isinstance(look, numbers.Integral)
            or not 1 <= int(look) <= MAX_LOOK):
        raise ValueError(f"navigation['look'] must be an integer in [1, {MAX_LOOK}], got "
                         f"{look!r}")
    if not MIN_CELL <= out["cell"] <= MAX_CELL:
        raise ValueError(f"navigation['cell'] must be in [{MIN_CELL}, {MAX_CELL}] m, got "
                         f"{out['cell']!r}")
    out["look"] = int(look)
    return out


def _pair(name: str, value: Any, unit: str) -> tuple[float, float]:
    """``(static, moving)``: two finite numbers > 0, one per kind of entity."""
    if not isinstance(value, (tuple, list, np.ndarray)) or np.shape(value) != (2,):
        raise ValueError(f"{name} must be two finite numbers > 0 [{unit}] (static, moving), "
                         f"got {value!r}")
    return _check(f"{name}[0]", value[0]), _check(f"{name}[1]", value[1])


def _check(name: str, value: Any, *, positive: bool = True) -> float:
    number = isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
    v = float(value) if number else math.nan
    if not (math.isfinite(v) and (v > 0 if positive else v >= 0)):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, "
                         f"got {value!r}")
    return v


class ResolvingPolicy:
    """A policy with deadlock resolution in its nominal layer (module docstring).

    Args:
        base: the policy whose actions are resolved (anything with SB3's ``predict`` acting on
            arrays of observation rows); ``None``: law (10) (:class:`~unicycle_env.agents.tracking.
            TrackingAgent`), resolved on its input u^o directly.
        action_type: the action space of the base policy (and of the returned actions).
        params: the :class:`~unicycle_env.params.VehicleParams` (``"wheel_torque"`` only).
        window, hold, progress, tolerance, gain, conflict_radius, side, about, control_dt:
            the tangential rule's parameters (:data:`RESOLVE_DEFAULTS`; ``window`` and
            ``progress`` default to :data:`DETOUR_DEFAULTS`' with the detour and navigation
            rules).
        rule: ``"tangent"`` (the tangential component at a stall), ``"detour"`` (module
            docstring) or ``"navigate"`` (the detour toward a carrot on the static map,
            :mod:`.navigate`; it needs :meth:`on_reset` after each reset) (:data:`RULES`).
        clearance, bias, hysteresis, leave, follow_gain, follow_time, leave_vehicles: the
            detour rule's parameters (:data:`DETOUR_DEFAULTS`), the navigation rule's too.
        navigation: the navigation rule's own parameters, a dict of some of the keys of
            :data:`.navigate.NAVIGATE_DEFAULTS` (the others keep their defaults).

    ``ValueError`` names a parameter out of its range. The rule needs the nearest sensed
    estimate: observations without neighbour slots (``n_neighbours=0``) are refused.
    """

    # What :func:`unicycle_env.agents.registry.make_policy` copies from the base policy.
    n_neighbours: int | None
    agents: str | None
    team_size: int | None
    leave_vehicles: bool = False  # (the default of a policy pickled before the option)

    def __init__(self, base: Policy | None = None, *, action_type: str = "acceleration",
                 params: VehicleParams | None = None,
                 window: float | None = None, hold: float = 2.0, progress: float | None = None,
                 tolerance: float = 0.1, gain: float = 2.0, conflict_radius: float | None = None,
                 side: str = "right", control_dt: float = 0.02, about: str = "goal",
                 rule: str = "tangent", clearance: tuple[float, float] = (0.62, 0.64),
                 bias: float = 0.2, hysteresis: float = 0.3, leave: float = 0.2,
                 follow_gain: float = 2.0,
                 follow_time: tuple[float, float] = (15.0, 15.0),
                 leave_vehicles: bool = False,
                 navigation: Mapping[str, Any] | None = None) -> None:
        from .tracking import TrackingAgent, check_action_type

        check_action_type(action_type, params)
        if side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {side!r}")
        if base is not None and not callable(getattr(base, "predict", None)):
            raise ValueError(f"base must be a policy with predict(), got {type(base).__name__}")
        if isinstance(base, ResolvingPolicy):
            raise ValueError("base is already a ResolvingPolicy: resolve a policy once")
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        self.rule = rule
        defaults = RESOLVE_DEFAULTS if rule == "tangent" else DETOUR_DEFAULTS
        self.navigation = _navigation(rule, navigation)
        self._fields: Any = None  # the navigation rule's map (on_reset)
        self._agents: list[str] | None = None  # its vehicles' names, in the world's order
        self._fresh = False  # on_reset since the last call
        self.window = _check("window", defaults["window"] if window is None else window)
        self.hold = _check("hold", hold, positive=False)
        self.progress = _check("progress",
                               defaults["progress"] if progress is None else progress,
                               positive=False)
        self.clearance = _pair("clearance", clearance, "m")
        self.bias = _check("bias", bias, positive=False)
        self.hysteresis = _check("hysteresis", hysteresis, positive=False)
        self.leave = _check("leave", leave, positive=False)
        self.follow_gain = _check("follow_gain", follow_gain, positive=False)
        self.follow_time = _pair("follow_time", follow_time, "s")
        if not isinstance(leave_vehicles, (bool, np.bool_)):
            raise ValueError(f"leave_vehicles must be True or False, got {leave_vehicles!r}")
        self.leave_vehicles = bool(leave_vehicles)
        self.tolerance = _check("tolerance", tolerance, positive=False)
        self.gain = _check("gain", gain)
        self.control_dt = _check("control_dt", control_dt)
        self.conflict_radius = (None if conflict_radius is None
                                else _check("conflict_radius", conflict_radius))
        if about not in ABOUT:
            raise ValueError(f"about must be one of {ABOUT}, got {about!r}")
        self.side, self.about, self.action_type, self.params = side, about, action_type, params
        self.tracking = TrackingAgent(action_type, params=params) if base is None else None
        self.base = base
        self._memory: dict | None = None

    @property
    def parameters(self) -> dict:
        """The rule's parameters: ``rule`` and the keys of :data:`RESOLVE_DEFAULTS` (and of
        :data:`DETOUR_DEFAULTS` for the detour rule)."""
        keys = list(RESOLVE_DEFAULTS) + (list(DETOUR_DEFAULTS) if self.rule != "tangent" else [])
        extra = {"navigation": dict(self.navigation)} if self.rule == "navigate" else {}
        return {"rule": self.rule, **{k: getattr(self, k) for k in keys}, **extra}

    @property
    def state_keys(self) -> tuple[str, ...]:
        """The names of the state's arrays (one number per row each)."""
        return _STATE if self.rule == "tangent" else DETOUR_STATE

    def reset(self) -> None:
        """Forget the state kept for calls without ``state`` (a new episode), and the
        navigation rule's map (give the next one with :meth:`on_reset`)."""
        self._memory = None
        self._fields = None

    def on_reset(self, world: Any, agents: Sequence[str] | None = None) -> None:
        """Take the static map of ``world`` (a :class:`~unicycle_env.world.World` just reset)
        for the episodes it starts: the navigation rule plans its fields on it
        (:mod:`.navigate`; rows ``b·N + i`` of the world's vehicles; ``agents``: the names of
        its N vehicles in the world's order, for PettingZoo's dicts of observations); the
        other rules ignore it. A base policy with an ``on_reset`` is given the world too."""
        hook = getattr(self.base, "on_reset", None)
        if hook is not None:
            hook(world)
        if self.rule != "navigate":
            return
        from .navigate import StaticMap, plan_fields

        names = None if agents is None else [str(a) for a in agents]
        if names is not None and len(names) != world.N:
            raise ValueError(f"agents has {len(names)} names; the world has {world.N} "
                             f"vehicles")
        self._agents = names
        self._fresh = True

        nav = self.navigation
        self._fields = plan_fields(
            StaticMap.of_world(world), world.front_points(), cell=nav["cell"],
            margin=nav["margin"], plan_clearance=nav["plan_clearance"], wall=nav["wall"],
            goal_cost=nav["goal_cost"], goal_radius=nav["goal_radius"])

    def reseed(self, c: int) -> None:
        """Reseed the policy under the resolution for batch ``c``, if it has seeds
        (:meth:`unicycle_env.agents.base.RandomPolicy.reseed`)."""
        reseed = getattr(self.base, "reseed", None)
        if reseed is not None:
            reseed(c)

    def initial_state(self, shape: tuple[int, ...]) -> dict:
        """The state of ``shape`` rows at the start of an episode."""
        return {k: np.zeros(shape) for k in self.state_keys}

    def resolve(self, obs: ArrayLike, state: dict,
                episode_start: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(action, resolving)`` for observation rows ``(..., D)``; ``state`` (arrays of the
        rows' shape) is advanced in place; ``resolving`` ``(...)`` marks the rows changed."""
        from .tracking import action_to_input, input_to_action

        obs = np.asarray(obs, dtype=float)
        if obs.ndim < 1 or obs.shape[-1] < _FIRST + 4:
            raise ValueError("the resolution rule needs the nearest sensed estimate: give "
                             "observations with n_neighbours >= 1 (rows of at least "
                             f"{_FIRST + 4} entries), got shape {obs.shape}")
        if self.rule == "navigate":  # a new episode needs its own map
            new = episode_start is not None and bool(np.any(episode_start))
            if new and self._fields is not None and not self._fresh:
                raise ValueError("an episode started without on_reset(world) since the last "
                                 "one: the navigation rule's map is of the last episode")
            self._fresh = False
        if episode_start is not None:
            start = np.broadcast_to(np.asarray(episode_start, dtype=bool), obs.shape[:-1])
            for k in self.state_keys:
                state[k] = np.where(start, 0.0, state[k])
        if self.rule != "tangent":
            seen, resolving = self._detour(obs, state)
            if self.tracking is not None:
                u = self.tracking.nominal_input(seen)
                return input_to_action(u, seen, self.action_type, self.params), resolving
            assert self.base is not None
            action, _ = self.base.predict(seen.astype(np.float32), deterministic=True)
            return np.asarray(action).reshape(obs.shape[:-1] + (2,)), resolving
        err, ref_v, vel = (obs[..., OBS[k]:OBS[k] + 2] for k in ("err", "ref_v", "vel"))
        rel, present = obs[..., _FIRST:_FIRST + 2], obs[..., _FIRST + 2] > 0.5
        conflict = present
        if self.conflict_radius is not None:
            conflict = conflict & (np.linalg.norm(rel, axis=-1) <= self.conflict_radius)
        far = np.linalg.norm(err, axis=-1) > self.tolerance
        speed = self.progress * obs[..., OBS["mu_bar"]] / obs[..., OBS["k"]]
        resolving = stall_update(state, progress_rate(err, vel, ref_v), conflict & far,
                                 dt=self.control_dt, window=self.window, hold=self.hold,
                                 progress_speed=speed) & present
        if self.tracking is not None:
            u = self.tracking.nominal_input(obs)
            action = input_to_action(u, obs, self.action_type, self.params)
        else:
            assert self.base is not None  # (no tracking agent: the base policy is given)
            action, _ = self.base.predict(obs.astype(np.float32), deterministic=True)
            action = np.asarray(action).reshape(obs.shape[:-1] + (2,))  # its dtype kept
        if not resolving.any():
            return action, resolving
        if self.tracking is None:
            u = action_to_input(action, obs, self.action_type, self.params)
        from unicycle_env.safety.avoidance import clip_to_disc

        mu = obs[..., OBS["mu_bar"]]
        about = -err if self.about == "goal" else rel
        resolved = resolved_input(clip_to_disc(u, mu), about, mu, self.gain, self.side)
        action = np.where(resolving[..., None],
                          input_to_action(resolved, obs, self.action_type, self.params), action)
        return action, resolving

    def _detour(self, obs: np.ndarray, state: dict) -> tuple[np.ndarray, np.ndarray]:
        """The detour rule (module docstring): ``(rows with the turned error, turned)``;
        ``state`` advanced in place."""
        shape = obs.shape[:-1]
        o = obs.reshape(-1, obs.shape[-1])
        st = {k: state[k].reshape(-1) for k in DETOUR_STATE}  # views: updated in place
        err = o[:, OBS["err"]:OBS["err"] + 2]
        L = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2)
        dt = self.control_dt
        slots = _slots(o, self.clearance)  # read once per call
        if self.leave_vehicles and slots[2].shape[1] < 2:
            raise ValueError(f"leave_vehicles=True needs at least 2 neighbour slots in the "
                             f"observation (n_neighbours >= 2) to tell that the vehicle "
                             f"followed is the only estimate sensed, got "
                             f"{slots[2].shape[1]}")
        near = _nearest(slots)
        sensed = near[5]
        going = st["mode"] == 0  # a stall starts following; following, nothing accumulates
        vel = o[:, OBS["vel"]:OBS["vel"] + 2]
        rate = progress_rate(err, vel, o[:, OBS["ref_v"]:OBS["ref_v"] + 2])
        aim, planned = err, None
        if self.rule == "navigate":  # toward the carrot (:mod:`.navigate`), which stands still;
            aim, planned = self._toward_carrot(err)  # a row without a tree: the detour rule
            rate = np.where(planned, progress_rate(aim, vel, np.zeros_like(vel)), rate)
        st["progress"][:], st["blocked"][:], enter = _stall(
            st["progress"], st["blocked"], rate, going & sensed & (L > self.tolerance),
            dt=dt, window=self.window,
            progress_speed=self.progress * o[:, OBS["mu_bar"]] / o[:, OBS["k"]])
        psi = _gap(aim, slots, self.bias, self.hysteresis, st["last"])
        if planned is not None:  # a disc's way around is the field's: follow vehicles only
            enter = enter & (near[4] | ~planned)
            psi = np.where(planned, _angle_from(-err, -rotate_error(aim, psi)), psi)
        turn = np.where(psi > 0, 1.0, np.where(psi < 0, -1.0, np.where(st["last"] != 0,
                                                                         st["last"], -1.0)))
        st["side"][:] = np.where(enter, np.where(near[4], -1.0, turn), st["side"])
        st["mode"][:] = np.where(enter, 1.0, st["mode"])
        st["start"][:] = np.where(enter, L, st["start"])
        st["follow"][:] = np.where(enter, 0.0, st["follow"])
        follow_psi = _follow(err, near, st["side"], self.follow_gain)
        following = st["mode"] == 1
        # Time followed in the static kind's seconds: a period following a vehicle counts
        # follow_time[0] / follow_time[1] of them (with equal times, exactly dt).
        per_period = dt * np.where(near[4], self.follow_time[0] / self.follow_time[1], 1.0)
        st["follow"][:] = np.where(following, st["follow"] + per_period, st["follow"])
        free = ~_blocked_to_reference(aim, slots)
        # A vehicle followed, the only estimate sensed: the way free is enough (it moves on).
        alone = (free & near[4] & (slots[2].sum(axis=1) == 1) if self.leave_vehicles
                 else np.zeros_like(free))
        done = following & (((L < st["start"] - self.leave) & free) | alone | ~sensed
                            | (st["follow"] > self.follow_time[0]))
        st["mode"][:] = np.where(done, 0.0, st["mode"])
        following = st["mode"] == 1
        psi = np.where(following, follow_psi, psi)
        st["last"][:] = np.where(following, st["side"],
                                 np.where(psi != 0, np.sign(psi), st["last"]))
        seen = o.copy()
        seen[:, OBS["err"]:OBS["err"] + 2] = rotate_error(err, psi)
        return seen.reshape(obs.shape), (psi != 0).reshape(shape)

    def _toward_carrot(self, err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(z − carrot [m] (R, 2), planned (R,))`` of tracking errors ``(R, 2)``
        (:mod:`.navigate`): the error itself in the rows without a tree."""
        f = self._fields
        if f is None:
            raise ValueError("the navigation rule plans on the world's static map: call "
                             "on_reset(world) after each reset (run_episodes does), before "
                             "the first action")
        if len(err) != len(f.goals):
            raise ValueError(f"{len(err)} observation rows for a map of {len(f.goals)} "
                             f"vehicles: give one row per vehicle of the mapped worlds, "
                             f"b·N + i")
        z = err + f.goals  # the front points (a set-point's error)
        nav = self.navigation
        aim = z - f.carrot(z, nav["look"], nav["near"])
        return np.where(f.planned[:, None], aim, err), f.planned

    def predict(self, observation: ArrayLike | Mapping[str, ArrayLike], state: Any = None,
                episode_start: ArrayLike | dict[str, bool] | None = None,
                deterministic: bool = True) -> tuple[np.ndarray | dict[str, np.ndarray], Any]:
        """SB3's ``predict``: arrays of rows ``(..., D)`` or agent dicts (PettingZoo); returns
        ``(action, state)`` (module docstring, *State*)."""
        names: list[str] | None
        if isinstance(observation, dict):
            names = list(observation)
            if self.rule == "navigate":  # the rows in the map's order, by name
                if self._agents is None or set(names) != set(self._agents):
                    raise ValueError(f"the navigation rule matches a dict's observations to "
                                     f"its map by name: give on_reset(world, agents=...) the "
                                     f"names of the world's vehicles in its order (got "
                                     f"{sorted(names)}, mapped {self._agents})")
                names = list(self._agents)
            obs = np.stack([np.asarray(observation[n]) for n in names])
        else:
            names, obs = None, np.asarray(observation)
        keep = state is None
        if keep:
            state = self._memory
        else:  # the caller carries the state: a later call without one starts afresh
            self._memory = None
        state = self._state_for(state, names, obs.shape[:-1])
        if isinstance(episode_start, dict):  # PettingZoo: per agent name
            if names is None:
                raise ValueError("episode_start is a dict of agent names but the observation "
                                 "is an array; give an array of the rows' shape")
            episode_start = np.array([bool(episode_start.get(n, False)) for n in names])
        action, _ = self.resolve(obs, state, episode_start)
        out = state if names is None else {n: {k: state[k][i] for k in self.state_keys}
                                           for i, n in enumerate(names)}
        if keep:
            self._memory = out
        if names is not None:
            return {n: action[i] for i, n in enumerate(names)}, out
        return action, out

    def _state_for(self, state: Any, names: Sequence[str] | None,
                   shape: tuple[int, ...]) -> dict:
        if state is None:
            return self.initial_state(shape)
        if names is not None:  # agent name -> that agent's numbers (new agents start fresh)
            fresh = self.initial_state(())
            return {k: np.array([state.get(n, fresh)[k] for n in names], dtype=float)
                    for k in self.state_keys}
        keys = self.state_keys
        if not (isinstance(state, dict) and set(state) == set(keys)
                and all(np.shape(state[k]) == shape for k in keys)):
            if state is self._memory:  # another stream of calls: start over
                return self.initial_state(shape)
            raise ValueError(f"state must be the dict this policy returned for observations "
                             f"of {shape} rows (keys {keys}), got {type(state).__name__}")
        return {k: np.array(state[k], dtype=float) for k in keys}

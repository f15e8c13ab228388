"""Optional compiled kernels (numba), each built from the package's own elementwise math.

Used when numba is importable and :data:`BACKEND` (the environment variable
``UNICYCLE_BACKEND`` at import) is not ``numpy``; otherwise the pure numpy path runs. The
kernels call the same elementwise functions as the numpy path (``*_terms`` of
:mod:`unicycle_env.dynamics`, :mod:`unicycle_env.actions`, :mod:`unicycle_env.sensing`,
:mod:`unicycle_env.trajectories`, :mod:`agents.tracking` and :mod:`safety.avoidance`),
compiled for scalars, so no equation is written twice; what the kernels add is plumbing (loops,
the order of the steps, the selection of the composition rule and of the nearest neighbours),
and tests check that both paths agree to 1e-12 over whole rollouts.

* :func:`world_step`: the whole control period of :meth:`World.step` — background vehicles'
  law (10), the shield (16), torques (5)/(2), saturation, RK4 of (1), the delay buffer,
  sensing with every error source (random numbers drawn by the caller from the env's RNG, in
  the numpy path's order), and the measurements.
* :func:`observe`: :meth:`ObservationLayout.build`.
* From :data:`PARALLEL_MIN_WORLDS` worlds on, both run one world per thread on all cores.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import types
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from agents.tracking import g_saturated_terms, law10_terms
from safety.avoidance import disc_scale, gamma_c, gradient_terms, law_terms, value_terms
from safety.base import intervention_terms
from safety.cbf import CBFQPFilter, barrier_terms, braking_terms, clearance
from safety.qp2 import TOL, line_circle_terms, line_line_terms, three_pieces_terms

from .actions import disc_to_square_terms, square_to_disc_terms
from .dynamics import (
    force_torque_terms,
    front_terms,
    front_velocity_terms,
    linearised_terms,
    linearising_terms,
    rhs_terms,
    wheel_terms,
)
from .rewards import reward_terms
from .sensing import clip_norm_terms, disc_noise_terms, quantize_terms
from .trajectories import lissajous_terms

__all__ = ["enabled", "rk4_torque_hold", "shield_inputs", "qp_solve", "ENTRY_KERNELS"]

try:  # pragma: no cover - depends on the installation
    import numba
except ImportError:  # pragma: no cover
    numba = None


BACKEND = os.environ.get("UNICYCLE_BACKEND", "auto").lower()
"""``"numpy"`` forces the numpy path; anything else uses numba when it is installed. Read from
the environment variable ``UNICYCLE_BACKEND`` at import; assign it to switch at run time."""


def enabled() -> bool:
    """Whether the compiled kernels are in use."""
    return numba is not None and BACKEND != "numpy"


# --- compilation and numba's on-disk cache ---------------------------------------------------
# Every kernel is a module-level function: the functions a kernel calls are module globals, not
# closure cells, so numba's cache key (bytecode, signature, CPU) is the same in every process
# and a fresh process (a subprocess env, a Ray worker) loads the kernels instead of compiling
# them. Only the entry kernels, the ones called from Python, are cached; the functions they call
# are compiled into them. numba checks a cached kernel against its own source file only, so
# every entry kernel is stamped with the contents of all the files its code comes from: an edit
# of any of them recompiles, and the cache holds one entry per kernel and signature.

_SOURCES = sorted({inspect.getsourcefile(f) for f in (
    rhs_terms, reward_terms, disc_to_square_terms, clip_norm_terms, lissajous_terms,
    g_saturated_terms, disc_scale, barrier_terms, line_circle_terms, intervention_terms)}
    | {__file__})
SOURCE_STAMP = hashlib.sha256(b"".join(Path(f).read_bytes() for f in _SOURCES)).digest()
"""sha256 of the source files of the kernels' code (this file and the ``*_terms`` modules):
the freshness stamp of every cached kernel."""


def _inner(fn):
    """A function the kernels call, compiled into them (identity without numba)."""
    return fn if numba is None else numba.njit(error_model="numpy")(fn)


_UNCACHED = False  # set when numba could not cache a kernel (warned once)


def _entry(fn, parallel: bool = False):
    """A kernel called from Python, cached on disk under :data:`SOURCE_STAMP`. The parallel
    variant of a function is a copy under another name (``<name>_parallel``): numba's cache key
    does not hold the compile options, so the two would otherwise share one entry."""
    if numba is None:
        return fn
    if parallel:
        fn = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_parallel",
                                fn.__defaults__, fn.__closure__)
        fn.__qualname__ += "_parallel"
    try:
        d = numba.njit(cache=True, parallel=parallel, error_model="numpy")(fn)
    except RuntimeError:  # no writable cache folder (numba: "no locator available")
        global _UNCACHED
        if not _UNCACHED:
            _UNCACHED = True
            warnings.warn("numba finds no writable cache folder: the kernels are compiled in "
                          "every process (a few seconds at its first step); set "
                          "NUMBA_CACHE_DIR to a writable folder", RuntimeWarning, stacklevel=2)
        return numba.njit(parallel=parallel, error_model="numpy")(fn)
    index = getattr(getattr(d, "_cache", None), "_cache_file", None)
    if hasattr(index, "_source_stamp"):
        index._source_stamp = SOURCE_STAMP
    return d


_rhs = _inner(rhs_terms)


@_inner
def _rk4_one(s0, s1, s2, s3, s4, a, b, rho, m, l, J, h, substeps):
    """RK4 of (1) for one vehicle under held torques: the stage loop both compiled integrators
    share (the same arithmetic as :func:`unicycle_env.dynamics.rk4`)."""
    f = _rhs
    for _ in range(substeps):
        k1 = f(s2, s3, s4, a, b, rho, m, l, J)
        k2 = f(s2 + 0.5 * h * k1[2], s3 + 0.5 * h * k1[3], s4 + 0.5 * h * k1[4],
               a, b, rho, m, l, J)
        k3 = f(s2 + 0.5 * h * k2[2], s3 + 0.5 * h * k2[3], s4 + 0.5 * h * k2[4],
               a, b, rho, m, l, J)
        k4 = f(s2 + h * k3[2], s3 + h * k3[3], s4 + h * k3[4], a, b, rho, m, l, J)
        w = h / 6.0
        s0 = s0 + w * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        s1 = s1 + w * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        s2 = s2 + w * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        s3 = s3 + w * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
        s4 = s4 + w * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
    return s0, s1, s2, s3, s4


@_entry
def _rk4_kernel(x, t, rho, m, l, J, dt, substeps):
    out = np.empty_like(x)
    h = dt / substeps
    P = rho.shape[0]
    for n in range(x.shape[0]):
        j = n % P
        (out[n, 0], out[n, 1], out[n, 2], out[n, 3],
         out[n, 4]) = _rk4_one(x[n, 0], x[n, 1], x[n, 2], x[n, 3], x[n, 4], t[n, 0], t[n, 1],
                               rho[j], m[j], l[j], J[j], h, substeps)
    return out


def rk4_torque_hold(state: np.ndarray, torques: np.ndarray, p, dt: float, substeps: int):
    """RK4 of (1) under held wheel torques, compiled; ``None`` when the shapes do not fit the
    kernel (state and torques with equal leading axes, parameters scalar or along the last
    leading axis), in which case the caller runs the numpy path."""
    lead = state.shape[:-1]
    if torques.shape[:-1] != lead or state.shape[-1] != 5 or not lead:
        return None
    par = [np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (p.rho, p.m, p.l, p.J)]
    P = par[0].shape[0]
    if any(q.shape != (P,) for q in par) or not (P == 1 or lead[-1] == P):
        return None
    x = np.ascontiguousarray(state, dtype=np.float64).reshape(-1, 5)
    t = np.ascontiguousarray(torques, dtype=np.float64).reshape(-1, 2)
    return _rk4_kernel(x, t, *par, float(dt), int(substeps)).reshape(state.shape)


RULE_IDS = {"saturated_sum": 0, "most_urgent": 1, "normalised_sum": 2}


# --- the fused step's named inputs and outputs ------------------------------------------------
class StepState(NamedTuple):
    """The world's arrays the step reads and updates in place (:class:`World` attributes)."""

    state: np.ndarray     # (B, N, 5) [x, y, φ, v, ω]
    t: np.ndarray         # (B,) time [s]
    ref: np.ndarray       # (B, N, 4, 2) Lissajous parameters of the references
    obst: np.ndarray      # (B, M, 2) obstacle centres [m]
    mover: np.ndarray     # (B, P, 4, 2) Lissajous parameters of the movers
    hist: np.ndarray      # (B, H, E, 2) past entity centres [m] (ring buffer)
    est: np.ndarray       # (B, N, E, 2) estimates ẑ_e [m]
    has_est: np.ndarray   # (B, N, E) an estimate is held
    drops: np.ndarray     # (B, N, E) consecutive lost samples
    sensed: np.ndarray    # (B, N, E) delayed centre within R


class StepControl(NamedTuple):
    """What one step is asked to do."""

    action: np.ndarray      # (B, N, 2) in [-1, 1] (clipped again here)
    torque: np.ndarray      # (N,) wheel-torque actions
    on: np.ndarray          # (1, N) or (B, N) shield switches
    shielding: np.ndarray   # (1, N) or (B, N) vehicles running a filter (on | cooperating)
    background: np.ndarray  # (N,) vehicles on law (10)
    any_on: bool            # some shield is on
    ptr: int                # the history's current slot


class StepConsts(NamedTuple):
    """Per-vehicle and per-pair constants, packed once per world (:func:`step_consts`)."""

    vp: np.ndarray         # (N, 13) vehicle parameters, columns VP_COLUMNS
    sens: np.ndarray       # (N, 6) sensing: noise radius, noise std, clip, quantum, dropout, R
    lag_lo: np.ndarray     # (N,) whole control periods of the delay
    lag_frac: np.ndarray   # (N,) fraction of a period of the delay
    max_drops: np.ndarray  # (N,) longest dropout hold [periods]
    gain_r: np.ndarray     # (N, E) design r [m]
    gain_R: np.ndarray     # (N, E) design R [m]
    gain_h: np.ndarray     # (N, E) design h [m]
    gain_K: np.ndarray     # (N, E) design K_a [m^4/s^2]
    not_self: np.ndarray   # (N, E)
    diam: np.ndarray       # (E,) body diameters [m]
    rule: int              # RULE_IDS
    dt: float              # control period [s]
    substeps: int          # RK4 steps per period
    arena: float           # half-width of the arena [m]
    weights: np.ndarray    # (4,) reward weights, in REWARD_TERMS' order
    eta: np.ndarray        # (E,) entity speed bounds [m/s]
    moving: np.ndarray     # (E,) 1.0 for vehicles and movers
    cooperative: np.ndarray  # (E,) the vehicles


class StepFilter(NamedTuple):
    """Which built-in filter the step runs and its options (:func:`step_filter`)."""

    kind: int          # FILTER_IDS
    gamma: float       # CBF-QP: class-K gain [1/s]
    eps: float         # CBF-QP: boundary layer [m]
    robust: float      # CBF-QP: 1.0 for the robust variant
    D: np.ndarray      # (N, E) CBF-QP: safety distances [m]


FILTER_IDS = {"avoidance": 0, "cbf": 1}
"""The built-in filters of the fused step (:class:`~safety.avoidance_filter.AvoidanceFilter`
and :class:`~safety.cbf.CBFQPFilter`; ``none`` switches every shield off instead)."""


class StepDraws(NamedTuple):
    """The random numbers of one sensing update (:meth:`World._draws`; empty when off)."""

    u: np.ndarray       # (B, N, E) disc-noise radii fractions
    angle: np.ndarray   # (B, N, E) disc-noise angles [rad]
    gauss: np.ndarray   # (B, N, E, 2) standard normal pairs
    drop: np.ndarray    # (B, N, E) dropout draws


VP_COLUMNS = ("rho", "m", "l", "J", "M", "k", "L", "mu_bar", "G", "kappa", "d", "v_limit",
              "omega_limit")
"""Columns of :attr:`StepConsts.vp` (``v_limit``, ``omega_limit``: the over-speed limits)."""
(VP_RHO, VP_M, VP_L_AXLE, VP_J, VP_TORQUE, VP_K, VP_L, VP_MU, VP_G, VP_KAPPA, VP_D, VP_VLIM,
 VP_WLIM) = range(len(VP_COLUMNS))


def _offsets(columns) -> dict[str, int]:
    out, at = {}, 0
    for name, width in columns:
        out[name] = at
        at += width
    return out


FLOAT_COLUMNS = (("u_nominal", 2), ("nearest_estimate", 1), ("action", 2),
                 ("u", 2), ("V", 1), ("slack", 1),
                 ("requested_torques", 2), ("torques", 2), ("min_distance", 1),
                 ("margin", 1), ("tracking_error", 1), ("reward_tracking", 1),
                 ("reward_effort", 1), ("reward_safety", 1), ("reward_contact", 1),
                 ("intervention", 1))
"""The float outputs of the step per vehicle, ``(name, width)`` in column order: u^o, the
nearest estimated distance, the applied action, u of the applied action, the paper's law's
largest avoidance value (17) over the sensed entities (its ``V`` diagnostic), the CBF-QP
filter's slack (its ``slack`` diagnostic), requested and applied torques, the measurements,
the reward terms and the intervention ‖u − u^o‖ of u and u^o
(:func:`safety.base.intervention_terms`, the infos' ``shield_intervention``)."""
BOOL_COLUMNS = (("shield_active", 1), ("saturated", 1), ("cost", 1), ("contact", 1),
                ("out_of_arena", 1), ("overspeed", 1))
"""The boolean outputs of the step per vehicle, in column order."""
_FO, _BO = _offsets(FLOAT_COLUMNS), _offsets(BOOL_COLUMNS)
N_FLOAT, N_BOOL = sum(w for _, w in FLOAT_COLUMNS), sum(w for _, w in BOOL_COLUMNS)
# Column indices as module constants (numba freezes globals into the compiled kernel).
F_UNOM, F_NEAR, F_ACT, F_U, F_V, F_SLACK = (_FO[k] for k in (
    "u_nominal", "nearest_estimate", "action", "u", "V", "slack"))
F_REQ, F_TQ, F_DMIN, F_MARGIN, F_TRACK = (_FO[k] for k in (
    "requested_torques", "torques", "min_distance", "margin", "tracking_error"))
F_REWARD = _FO["reward_tracking"]  # the four reward terms follow in REWARD_TERMS' order
F_INTERV = _FO["intervention"]
B_ACTIVE, B_SAT, B_COST, B_CONTACT, B_ARENA, B_SPEED = (_BO[k] for k, _ in BOOL_COLUMNS)


_grad, _value, _gamma_c = _inner(gradient_terms), _inner(value_terms), _inner(gamma_c)
_law, _scale = _inner(law_terms), _inner(disc_scale)
_interv = _inner(intervention_terms)


@_inner
def _shield_one(ux, uy, rel, mask, r, R, h, K, mu, rule, values):
    """``(active, u_x, u_y)`` for the input u^o (already within the disc) of one vehicle;
    ``rel`` ``(E, 2)`` are ``z − ẑ_e``, ``values`` ``(E,)`` receives (17)."""
    sx = sy = bx = by = 0.0
    best = -1.0
    acts = False
    for e in range(rel.shape[0]):
        if not mask[e]:
            continue
        zx, zy = rel[e, 0], rel[e, 1]
        gx, gy = _grad(zx, zy, r[e], R[e], h[e], mu, K[e])
        g_, c_ = _gamma_c(r[e], R[e], h[e], mu)
        values[e] = _value(zx, zy, r[e], R[e], h[e], mu, g_, c_)
        if np.sqrt(zx * zx + zy * zy) < R[e]:
            acts = True
        n = np.sqrt(gx * gx + gy * gy)
        if n > best:
            best, bx, by = n, gx, gy
        sx += gx
        sy += gy
    if not acts:
        return False, ux, uy
    if rule == 1:
        cx, cy = bx, by
    elif rule == 0:
        f = _scale(np.sqrt(sx * sx + sy * sy), mu)
        cx, cy = sx * f, sy * f
    else:
        tn = np.sqrt(sx * sx + sy * sy)
        if tn > 1e-9 * best:
            cx, cy = sx * (best / tn), sy * (best / tn)
        else:
            cx, cy = bx, by
    f = _scale(np.sqrt(ux * ux + uy * uy), mu)
    u1, u2 = _law(ux, uy, cx, cy, mu, f)
    return True, u1, u2


@_entry
def _shield_kernel(u_in, rel, mask, r, R, h, mu, K, rule):
    M, E = rel.shape[0], rel.shape[1]
    P = mu.shape[0]
    out = u_in.copy()
    active = np.zeros(M, dtype=np.bool_)
    values = np.zeros((M, E))
    for q in range(M):
        j = q % P
        active[q], out[q, 0], out[q, 1] = _shield_one(u_in[q, 0], u_in[q, 1], rel[q], mask[q],
                                                      r[j], R[j], h[j], K[j], mu[j], rule,
                                                      values[q])
    return out, active, values


def shield_inputs(u_nominal, rel, mask, r, R, h, mu_bar, K_a, rule: str):
    """Compiled form of :meth:`unicycle_env.world.World.shield_inputs` for ``(B, N, ...)``
    arrays with ``(N, E)`` gain tables: returns ``(u, active, values)``."""
    B, N, E = mask.shape
    u, active, values = _shield_kernel(
        np.ascontiguousarray(u_nominal, dtype=np.float64).reshape(-1, 2),
        np.ascontiguousarray(rel, dtype=np.float64).reshape(-1, E, 2),
        np.ascontiguousarray(mask).reshape(-1, E), r, R, h,
        np.ascontiguousarray(mu_bar, dtype=np.float64), K_a, RULE_IDS[rule])
    return u.reshape(B, N, 2), active.reshape(B, N), values.reshape(B, N, E)


# The exact two-variable QP of :mod:`safety.qp2` for one program, compiled: the same candidates
# (the faces of the feasible set, then the smallest uniform slack) from the same elementwise
# primitives, in the same order, so it equals :func:`safety.qp2.solve`.
_lc, _ll = _inner(line_circle_terms), _inner(line_line_terms)
_three = _inner(three_pieces_terms)


@_inner
def _qp_unit(ax, ay, b, K):
    for q in range(K):
        n = np.sqrt(ax[q] * ax[q] + ay[q] * ay[q])  # the spec's scaling
        if not n > 0:
            n = 1.0
        ax[q], ay[q], b[q] = ax[q] / n, ay[q] / n, b[q] / n

@_inner
def _qp_live(mask, b, q, rho):
    """Row q applies and can bind (b > −ρ; the spec drops the others, see qp2)."""
    return mask[q] and b[q] > -rho

@_inner
def _qp_consider(x, y, u0x, u0y, ax, ay, b, mask, K, rho, tol, best, bx, by):
    """The candidate (x, y) kept if feasible and strictly nearer than the best so far
    (the spec's argmin: the first of equal distances)."""
    if not (np.isfinite(x) and np.isfinite(y)):
        return best, bx, by
    lim = rho * (1 + 1e-12) + tol
    if not x * x + y * y <= lim * lim:  # the spec's disc test
        return best, bx, by
    dist = (x - u0x) ** 2 + (y - u0y) ** 2
    if not dist < best:
        return best, bx, by
    for q in range(K):
        if _qp_live(mask, b, q, rho) and x * ax[q] + y * ay[q] < b[q] - tol:
            return best, bx, by
    return dist, x, y

@_inner
def _qp_project(u0x, u0y, ax, ay, b, mask, rho, K):
    """``(x, y, feasible)`` of :func:`safety.qp2.project` (rows already unit-scaled)."""
    big = 0.0
    for q in range(K):
        if _qp_live(mask, b, q, rho):
            big = max(big, abs(b[q]))
    n0 = np.hypot(u0x, u0y)
    tol = TOL * max(rho, big, n0)
    best, bx, by = np.inf, np.nan, np.nan
    best, bx, by = _qp_consider(u0x, u0y, u0x, u0y, ax, ay, b, mask, K, rho, tol, best, bx,
                            by)
    done = best == 0.0  # u° itself: no later candidate is strictly nearer
    if n0 > 0:  # radial
        x, y = u0x / n0 * rho, u0y / n0 * rho
    else:
        x, y = rho, 0.0
    if not done:
        best, bx, by = _qp_consider(x, y, u0x, u0y, ax, ay, b, mask, K, rho, tol, best, bx,
                                by)
    for q in range(0 if done else K):  # feet
        if _qp_live(mask, b, q, rho):
            v = b[q] - (ax[q] * u0x + ay[q] * u0y)
            best, bx, by = _qp_consider(u0x + v * ax[q], u0y + v * ay[q], u0x, u0y, ax, ay, b,
                                    mask, K, rho, tol, best, bx, by)
    for q in range(0 if done else K):  # line–circle
        if _qp_live(mask, b, q, rho):
            x1, y1, x2, y2, ok = _lc(ax[q], ay[q], b[q], rho, tol)
            if ok > 0:
                best, bx, by = _qp_consider(x1, y1, u0x, u0y, ax, ay, b, mask, K, rho, tol,
                                        best, bx, by)
                best, bx, by = _qp_consider(x2, y2, u0x, u0y, ax, ay, b, mask, K, rho, tol,
                                        best, bx, by)
    for q in range(0 if done else K):  # line–line, q < p
        for p in range(q + 1, K):
            if _qp_live(mask, b, q, rho) and _qp_live(mask, b, p, rho):
                x, y, ok = _ll(ax[q], ay[q], b[q], ax[p], ay[p], b[p])
                if ok > 0:
                    best, bx, by = _qp_consider(x, y, u0x, u0y, ax, ay, b, mask, K, rho, tol,
                                            best, bx, by)
    if not best < np.inf:
        return np.nan, np.nan, False
    f = _scale(np.hypot(bx, by), rho)  # onto the rim, as the spec (within 1e-14: as it is)
    return bx * f, by * f, True

@_inner
def _qp_piece_max(x, y, ax, ay, b, mask, K):
    out = -np.inf
    for q in range(K):
        if mask[q]:
            out = max(out, b[q] - (x * ax[q] + y * ay[q]))
    return out

@_inner
def _qp_slack_at(x, y, ax, ay, b, mask, K, lim, best, bx, by):
    if np.isfinite(x) and np.isfinite(y) and np.hypot(x, y) <= lim:
        v = _qp_piece_max(x, y, ax, ay, b, mask, K)
        if v < best:
            return v, x, y
    return best, bx, by

@_inner
def _qp_min_slack(ax, ay, b, mask, rho, K):
    """:func:`safety.qp2.min_slack` and its minimiser ``(s, x, y)`` (rows unit-scaled)."""
    anyk = False
    for q in range(K):
        anyk = anyk or mask[q]
    if not anyk:
        return -np.inf, 0.0, 0.0
    lim = rho * (1 + 1e-12)
    best, bx, by = _qp_slack_at(0.0, 0.0, ax, ay, b, mask, K, lim, np.inf, 0.0, 0.0)
    for q in range(K):  # each applying piece's best on the circle
        if mask[q]:
            best, bx, by = _qp_slack_at(rho * ax[q], rho * ay[q], ax, ay, b, mask, K, lim,
                                    best, bx, by)
    for q in range(K):  # two applying pieces equal on the circle, q < p
        for p in range(q + 1, K):
            if not (mask[q] and mask[p]):
                continue
            dax, day, db = ax[q] - ax[p], ay[q] - ay[p], b[q] - b[p]
            dn = np.hypot(dax, day)
            if not dn > 1e-12:
                continue
            x1, y1, x2, y2, ok = _lc(dax / dn, day / dn, db / dn, rho, 0.0)
            if ok > 0:
                best, bx, by = _qp_slack_at(x1, y1, ax, ay, b, mask, K, lim, best, bx, by)
                best, bx, by = _qp_slack_at(x2, y2, ax, ay, b, mask, K, lim, best, bx, by)
    for q in range(K):  # three pieces equal inside
        for p in range(q + 1, K):
            for r in range(p + 1, K):
                if not (mask[q] and mask[p] and mask[r]):
                    continue
                x, y, ok = _three(ax[q], ay[q], b[q], ax[p], ay[p], b[p], ax[r], ay[r], b[r])
                if ok > 0:
                    best, bx, by = _qp_slack_at(x, y, ax, ay, b, mask, K, lim, best, bx, by)
    return best, bx, by

@_inner
def _qp_solve(u0x, u0y, ax, ay, b, mask, rho, K, wb):
    """``(x, y, slack)`` of :func:`safety.qp2.solve`, with the same scalings in the same
    order (at the smallest slack the relaxed set is a point, whose position moves as the
    square root of a rounding difference). ``ax, ay, b`` are scaled in place; ``wb``
    scratch."""
    _qp_unit(ax, ay, b, K)
    x, y, ok = _qp_project(u0x, u0y, ax, ay, b, mask, rho, K)
    if ok:
        return x, y, 0.0
    s, sx, sy = _qp_min_slack(ax, ay, b, mask, rho, K)
    s = max(s, 0.0)
    for q in range(K):
        wb[q] = b[q] - s
    x, y, ok = _qp_project(u0x, u0y, ax, ay, wb, mask, rho, K)
    if not ok:  # the relaxed point missed by more than the tolerance: the minimiser
        x, y = sx, sy
    return x, y, s


@_entry
def _qp_kernel(u0, a, b, rho, mask):
    M, K = b.shape
    out = np.empty((M, 2))
    slack = np.empty(M)
    ax, ay, bb, wb = np.empty(K), np.empty(K), np.empty(K), np.empty(K)
    for m in range(M):
        for q in range(K):
            ax[q], ay[q], bb[q] = a[m, q, 0], a[m, q, 1], b[m, q]
        out[m, 0], out[m, 1], slack[m] = _qp_solve(u0[m, 0], u0[m, 1], ax, ay, bb, mask[m],
                                                   rho[m], K, wb)
    return out, slack


def qp_solve(u0, a, b, rho, mask=None):
    """The compiled :func:`safety.qp2.solve` for ``(..., 2)``, ``(..., K, 2)``, ``(..., K)``
    arrays (tested equal to it): ``(u, slack)``."""
    from safety.qp2 import _finite

    u0, a, b, rho = _finite(u0, a, b, rho)
    lead, K = u0.shape[:-1], np.shape(b)[-1]
    mask = np.ones(np.shape(b), bool) if mask is None else np.asarray(mask, bool)
    rho = np.broadcast_to(np.asarray(rho, float), lead)
    M = int(np.prod(lead))
    u, s = _qp_kernel(np.ascontiguousarray(u0.reshape(-1, 2)),
                               np.ascontiguousarray(np.asarray(a, float).reshape(M, K, 2)),
                               np.ascontiguousarray(np.asarray(b, float).reshape(M, K)),
                               np.ascontiguousarray(rho.reshape(-1)),
                               np.ascontiguousarray(mask.reshape(M, K)))
    return u.reshape(lead + (2,)), s.reshape(lead)


# The CBF-QP filter (:class:`safety.cbf.CBFQPFilter`) of one vehicle, compiled from the same
# :func:`~safety.cbf.braking_terms`, :func:`~safety.cbf.barrier_terms` and QP.
_brake, _barrier = _inner(braking_terms), _inner(barrier_terms)


@_inner
def _cbf_one(ux, uy, rel, vx, vy, sensed, R, D, eps, gamma, robust, mu, k, eta, moving,
             cooperative, on_row, ax, ay, bb, mk, wb):
    """``(active, u_x, u_y, slack)`` for the input u° (within the disc) of one vehicle."""
    E = rel.shape[0]
    N = on_row.shape[0]
    K = 0  # the applying constraints, compacted in entity order (the QP's order)
    for e in range(E):
        if not sensed[e] or not np.hypot(rel[e, 0], rel[e, 1]) < R[e]:
            continue
        coop = 1.0 if (e < N and on_row[e] and cooperative[e]) else 0.0
        a, beta, w = _brake(mu, k, eta[e], moving[e], coop, robust)
        ax[K], ay[K], bb[K], _ = _barrier(rel[e, 0], rel[e, 1], vx, vy, D[e], eps, a, beta,
                                          w, k, gamma)
        mk[K] = True
        K += 1
    if K == 0:
        return False, ux, uy, 0.0
    x, y, s = _qp_solve(ux, uy, ax, ay, bb, mk, mu, K, wb)
    if s > 0 or x != ux or y != uy:  # the program changed u°
        return True, x, y, s
    return False, ux, uy, 0.0


_rewards = _inner(reward_terms)
_front, _lin, _lin_inv = _inner(front_terms), _inner(linearising_terms), _inner(linearised_terms)
_fvel, _wheel, _ft = _inner(front_velocity_terms), _inner(wheel_terms), _inner(force_torque_terms)
_s2d, _d2s = _inner(square_to_disc_terms), _inner(disc_to_square_terms)
_liss, _gsat, _law10 = _inner(lissajous_terms), _inner(g_saturated_terms), _inner(law10_terms)
_dnoise, _cnoise = _inner(disc_noise_terms), _inner(clip_norm_terms)
_quant = _inner(quantize_terms)


@_inner
def _clip1(a):
    return min(max(a, -1.0), 1.0)

@_inner
def _nominal(x, a1, a2, tq, mu, M, rho, m, J, l, k, L):
    """u^o of an action (:meth:`World.nominal_inputs`)."""
    if tq:
        f, tau = _ft(x[3], x[4], a1 * M, a2 * M, rho, m, J, l, k)
        return _lin_inv(x[2], x[3], x[4], f, tau, L)
    d1, d2 = _s2d(a1, a2)
    return mu * d1, mu * d2

def _step_kernel(st, ctl, c, fc, dr, out_f, out_b):
    """The whole control period of :meth:`World.step` for B worlds in one compiled call."""
    # The five tuples in the field order of StepState, StepControl, StepConsts (packed:
    # _consts_tuple), StepFilter and StepDraws (plain tuples: numba dispatches on them
    # without the slow typeof path).
    state, t, ref, obst, mover, hist, est, has_est, drops, sensed = st
    action, torque, on, shielding, background, any_on, ptr = ctl
    B, N, E = est.shape[0], est.shape[1], est.shape[2]
    (vp, sens, lag_lo, lag_frac, max_drops, gr, gR, gh, gK, not_self, diam, rule, dt,
     substeps, arena, weights, eta, moving, cooperative) = _unpack_consts(c, N, E)
    fkind, fgamma, feps, frobust, fD = fc
    draws_u, draws_ang, draws_g, draws_drop = dr
    Mo = obst.shape[1]
    H = hist.shape[1]
    new_ptr = (ptr + 1) % H
    h_ = dt / substeps
    # Scratch of every world, allocated once per step (views inside the loop): z_i − ẑ_e
    # of one vehicle for the shield, its values (17), the CBF-QP's constraints and its
    # solver's scratch.
    rel_all, q_all, val_all = np.empty((B, E, 2)), np.empty((B, 4, E)), np.empty((B, E))
    qm_all = np.empty((B, E), dtype=np.bool_)
    bad = 0  # vehicles whose state is no longer finite
    for b in numba.prange(B):  # worlds are independent (threads when compiled parallel)
        rel, qm, values = rel_all[b], qm_all[b], val_all[b]
        qx, qy, qb, qw = q_all[b, 0], q_all[b, 1], q_all[b, 2], q_all[b, 3]
        # --- actions: background vehicles run law (10); shields act on the others ------
        for i in range(N):
            rho, m, l, J, M, k = (vp[i, VP_RHO], vp[i, VP_M], vp[i, VP_L_AXLE], vp[i, VP_J],
                                  vp[i, VP_TORQUE], vp[i, VP_K])
            L, mu, G, kap = vp[i, VP_L], vp[i, VP_MU], vp[i, VP_G], vp[i, VP_KAPPA]
            x = state[b, i]
            zx, zy = _front(x[0], x[1], x[2], L)
            a1, a2 = _clip1(action[b, i, 0]), _clip1(action[b, i, 1])
            if background[i]:
                zd1, vd1, ad1 = _liss(t[b], ref[b, i, 0, 0], ref[b, i, 1, 0],
                                     ref[b, i, 2, 0], ref[b, i, 3, 0])
                zd2, vd2, ad2 = _liss(t[b], ref[b, i, 0, 1], ref[b, i, 1, 1],
                                     ref[b, i, 2, 1], ref[b, i, 3, 1])
                g1, g2 = _gsat(zx - zd1, zy - zd2, kap, G)
                u1, u2 = _law10(ad1, vd1, k, g1), _law10(ad2, vd2, k, g2)
                f = _scale(np.sqrt(u1 * u1 + u2 * u2), mu)
                a1, a2 = _d2s((u1 * f) / mu, (u2 * f) / mu)
                a1, a2 = _clip1(a1), _clip1(a2)
            tq = torque[i]
            un1, un2 = _nominal(x, a1, a2, tq, mu, M, rho, m, J, l, k, L)
            out_f[b, i, F_UNOM], out_f[b, i, F_UNOM + 1] = un1, un2
            nearest = np.inf
            active = False
            rq1 = rq2 = np.nan  # the shield's torque request (torque actions)
            for e in range(E):
                if sensed[b, i, e]:
                    rx, ry = zx - est[b, i, e, 0], zy - est[b, i, e, 1]
                    nearest = min(nearest, np.sqrt(rx * rx + ry * ry))
            for e in range(E):  # (17) of the entities the shield sees (0 elsewhere)
                values[e] = 0.0
            if any_on and on[b % on.shape[0], i]:
                f = _scale(np.sqrt(un1 * un1 + un2 * un2), mu)
                for e in range(E):
                    rel[e, 0], rel[e, 1] = zx - est[b, i, e, 0], zy - est[b, i, e, 1]
                slack = 0.0
                if fkind == 0:
                    active, us1, us2 = _shield_one(un1 * f, un2 * f, rel, sensed[b, i],
                                                  gr[i], gR[i], gh[i], gK[i], mu, rule,
                                                  values)
                else:
                    vx, vy = _fvel(x[2], x[3], x[4], L)
                    active, us1, us2, slack = _cbf_one(
                        un1 * f, un2 * f, rel, vx, vy, sensed[b, i], gR[i], fD[i], feps,
                        fgamma, frobust, mu, k, eta, moving, cooperative,
                        shielding[b % shielding.shape[0]], qx, qy, qb, qm, qw)
                    if active:  # onto the disc, as the world does with any filter's u
                        g = _scale(np.sqrt(us1 * us1 + us2 * us2), mu)
                        us1, us2 = us1 * g, us2 * g
                out_f[b, i, F_SLACK] = slack
                if not active and tq and f < 1.0:  # bounded torque request (Lemma 2.1)
                    active, us1, us2 = True, un1 * f, un2 * f
                if active:
                    if tq:
                        f4, tau4 = _lin(x[2], x[3], x[4], us1, us2, L)
                        rq1, rq2 = _wheel(x[3], x[4], f4, tau4, rho, m, J, l, k)
                        a1, a2 = rq1 / M, rq2 / M
                    else:
                        a1, a2 = _d2s(us1 / mu, us2 / mu)
                    a1, a2 = _clip1(a1), _clip1(a2)
            else:
                out_f[b, i, F_SLACK] = 0.0
            vmax = 0.0
            for e in range(E):
                vmax = max(vmax, values[e])
            out_f[b, i, F_V] = vmax
            out_b[b, i, B_ACTIVE] = active
            out_f[b, i, F_NEAR] = nearest
            out_f[b, i, F_ACT], out_f[b, i, F_ACT + 1] = a1, a2
            # --- torques from the (shielded) action, saturation, RK4 ------------------
            u1, u2 = _nominal(x, a1, a2, tq, mu, M, rho, m, J, l, k, L)
            out_f[b, i, F_U], out_f[b, i, F_U + 1] = u1, u2
            out_f[b, i, F_INTERV] = _interv(u1 - un1, u2 - un2)
            if tq:
                tl, tr = a1 * M, a2 * M
            else:
                f5, tau5 = _lin(x[2], x[3], x[4], u1, u2, L)
                tl, tr = _wheel(x[3], x[4], f5, tau5, rho, m, J, l, k)
            if active and tq:  # the shield's request, which clipping the action hides
                out_f[b, i, F_REQ], out_f[b, i, F_REQ + 1] = rq1, rq2
            else:
                out_f[b, i, F_REQ], out_f[b, i, F_REQ + 1] = tl, tr
            al, ar = min(max(tl, -M), M), min(max(tr, -M), M)
            out_f[b, i, F_TQ], out_f[b, i, F_TQ + 1] = al, ar
            # saturated: a request beyond ±M (not the round trip through the action)
            out_b[b, i, B_SAT] = abs(out_f[b, i, F_REQ]) > M or abs(out_f[b, i, F_REQ + 1]) > M
        for i in range(N):
            al, ar = out_f[b, i, F_TQ], out_f[b, i, F_TQ + 1]
            s0, s1, s2, s3, s4 = _rk4_one(state[b, i, 0], state[b, i, 1], state[b, i, 2],
                                         state[b, i, 3], state[b, i, 4], al, ar,
                                         vp[i, VP_RHO], vp[i, VP_M], vp[i, VP_L_AXLE],
                                         vp[i, VP_J], h_, substeps)
            state[b, i, 0], state[b, i, 1], state[b, i, 2] = s0, s1, s2
            state[b, i, 3], state[b, i, 4] = s3, s4
            if not (np.isfinite(s0) and np.isfinite(s1) and np.isfinite(s2)
                    and np.isfinite(s3) and np.isfinite(s4)):
                bad += 1  # World.step raises (the numpy path's check, not repeated in Python)
        t[b] = t[b] + dt
        # --- entity centres at the new time, into the history --------------------------
        for i in range(N):
            hist[b, new_ptr, i, 0], hist[b, new_ptr, i, 1] = state[b, i, 0], state[b, i, 1]
        for j in range(Mo):
            hist[b, new_ptr, N + j, 0] = obst[b, j, 0]
            hist[b, new_ptr, N + j, 1] = obst[b, j, 1]
        for j in range(mover.shape[1]):
            for ax in range(2):
                z_, _, _ = _liss(t[b], mover[b, j, 0, ax], mover[b, j, 1, ax],
                                mover[b, j, 2, ax], mover[b, j, 3, ax])
                hist[b, new_ptr, N + Mo + j, ax] = z_
        # --- sensing and measurements ----------------------------------------------------
        for i in range(N):
            L, mu = vp[i, VP_L], vp[i, VP_MU]
            x = state[b, i]
            zx, zy = _front(x[0], x[1], x[2], L)
            lo = (new_ptr - lag_lo[i]) % H
            hi = (new_ptr - lag_lo[i] - 1) % H
            fr = lag_frac[i]
            zd1, _, _ = _liss(t[b], ref[b, i, 0, 0], ref[b, i, 1, 0], ref[b, i, 2, 0],
                             ref[b, i, 3, 0])
            zd2, _, _ = _liss(t[b], ref[b, i, 0, 1], ref[b, i, 1, 1], ref[b, i, 2, 1],
                             ref[b, i, 3, 1])
            ex, ey = zx - zd1, zy - zd2
            dmin = np.inf
            margin = np.inf
            cost = contact = False
            for e in range(E):
                px, py = hist[b, new_ptr, e, 0], hist[b, new_ptr, e, 1]
                ox, oy = zx - px, zy - py
                dist = np.sqrt(ox * ox + oy * oy)
                # the gate: the delayed noise-free centre within R (see World._sense)
                m1 = (1.0 - fr) * hist[b, lo, e, 0] + fr * hist[b, hi, e, 0]
                m2 = (1.0 - fr) * hist[b, lo, e, 1] + fr * hist[b, hi, e, 1]
                sx, sy = zx - m1, zy - m2
                inside = (np.sqrt(sx * sx + sy * sy) <= sens[i, 5]) and not_self[i, e]
                sensed[b, i, e] = inside
                if inside:  # only entities in range are measured (see World._sense)
                    if draws_u.size:
                        n1, n2 = _dnoise(sens[i, 0], draws_u[b, i, e], draws_ang[b, i, e])
                        m1, m2 = m1 + n1, m2 + n2
                    if draws_g.size:
                        std = sens[i, 1]
                        g1, g2 = _cnoise(draws_g[b, i, e, 0] * std,
                                        draws_g[b, i, e, 1] * std, sens[i, 2] * std)
                        m1, m2 = m1 + g1, m2 + g2
                    m1, m2 = _quant(m1, sens[i, 3]), _quant(m2, sens[i, 3])
                    fresh = True
                    if draws_drop.size:
                        fresh = ((not (draws_drop[b, i, e] < sens[i, 4]))
                                 or drops[b, i, e] >= max_drops[i] or not has_est[b, i, e])
                    if fresh:
                        est[b, i, e, 0], est[b, i, e, 1] = m1, m2
                        drops[b, i, e] = 0
                    else:
                        drops[b, i, e] += 1
                else:
                    drops[b, i, e] = 0
                has_est[b, i, e] = inside
                if not_self[i, e]:
                    dmin = min(dmin, dist)
                    margin = min(margin, dist - gr[i, e])
                    if dist < gr[i, e]:
                        cost = True
                    cx_, cy_ = x[0] - px, x[1] - py
                    if np.sqrt(cx_ * cx_ + cy_ * cy_) < 0.5 * (vp[i, VP_D] + diam[e]):
                        contact = True
            track = np.sqrt(ex * ex + ey * ey)
            out_f[b, i, F_DMIN], out_f[b, i, F_MARGIN] = dmin, margin
            out_f[b, i, F_TRACK] = track
            out_b[b, i, B_COST], out_b[b, i, B_CONTACT] = cost, contact
            u1, u2 = out_f[b, i, F_U], out_f[b, i, F_U + 1]
            r1, r2, r3, r4 = _rewards(track, u1, u2, mu, cost, contact, weights[0],
                                     weights[1], weights[2], weights[3])
            out_f[b, i, F_REWARD], out_f[b, i, F_REWARD + 1] = r1, r2
            out_f[b, i, F_REWARD + 2], out_f[b, i, F_REWARD + 3] = r3, r4
            out_b[b, i, B_ARENA] = abs(zx) > arena or abs(zy) > arena
            out_b[b, i, B_SPEED] = (abs(x[3]) > vp[i, VP_VLIM]) or (abs(x[4]) > vp[i, VP_WLIM])
    return new_ptr, bad


def _observe_kernel(state, t, ref, consts, est, sensed, moving, K, out):
    """The compiled :meth:`ObservationLayout.build` of B worlds into ``out``."""
    B, N, E = est.shape[0], est.shape[1], est.shape[2]
    taken_all = np.zeros((B, E), dtype=np.bool_)
    dist_all = np.empty((B, E))
    for b in numba.prange(B):
        taken, dist = taken_all[b], dist_all[b]
        for i in range(N):
            x = state[b, i]
            L = consts[i, 4]
            zx, zy = _front(x[0], x[1], x[2], L)
            row = out[b, i]
            for ax in range(2):
                z_, v_, a_ = _liss(t[b], ref[b, i, 0, ax], ref[b, i, 1, ax], ref[b, i, 2, ax],
                                  ref[b, i, 3, ax])
                row[ax] = (zx if ax == 0 else zy) - z_
                row[2 + ax] = v_
                row[4 + ax] = a_
            row[6], row[7] = _fvel(x[2], x[3], x[4], L)
            row[8], row[9] = np.cos(x[2]), np.sin(x[2])
            row[10], row[11] = x[3], x[4]
            for c in range(4):
                row[12 + c] = consts[i, c]
            for e in range(E):
                taken[e] = False
                if sensed[b, i, e]:
                    rx, ry = est[b, i, e, 0] - zx, est[b, i, e, 1] - zy
                    dist[e] = np.sqrt(rx * rx + ry * ry)
                else:
                    dist[e] = np.inf
            for j in range(K):
                base = 16 + 4 * j
                best = -1
                for e in range(E):  # the stable order: smallest distance, then index
                    if not taken[e] and sensed[b, i, e] and (best < 0 or dist[e] < dist[best]):
                        best = e
                if best < 0:
                    row[base] = row[base + 1] = row[base + 2] = row[base + 3] = 0.0
                    continue
                taken[best] = True
                row[base] = est[b, i, best, 0] - zx
                row[base + 1] = est[b, i, best, 1] - zy
                row[base + 2] = 1.0
                row[base + 3] = 1.0 if moving[best] else 0.0


PARALLEL_MIN_WORLDS = 64
"""From this many worlds on, the step and observation kernels run on all cores (numba threads,
one world per iteration); below, one thread (the thread start-up would dominate)."""


_KERNELS = {"step": (_entry(_step_kernel), _entry(_step_kernel, parallel=True)),
            "observe": (_entry(_observe_kernel), _entry(_observe_kernel, parallel=True))}
"""The step and observation kernels, ``(serial, parallel)``; ``numba.prange`` is ``range`` in
the first."""

_step_serial, _observe_serial = _KERNELS["step"][0], _KERNELS["observe"][0]


def _step_observe_kernel(st, ctl, c, fc, dr, out_f, out_b, oc, moving, K, obs):
    """The serial step kernel, then the serial observation kernel of the new state into
    ``obs``: one call from Python for an env's step and its observations."""
    res = _step_serial(st, ctl, c, fc, dr, out_f, out_b)
    _observe_serial(st[0], st[1], st[2], oc, st[6], st[9], moving, K, obs)
    return res


_STEP_OBSERVE = _entry(_step_observe_kernel)

ENTRY_KERNELS = {"rk4": _rk4_kernel, "shield": _shield_kernel, "qp": _qp_kernel,
                 "step": _KERNELS["step"][0], "step_parallel": _KERNELS["step"][1],
                 "step_observe": _STEP_OBSERVE,
                 "observe": _KERNELS["observe"][0],
                 "observe_parallel": _KERNELS["observe"][1]}
"""Every kernel called from Python (numba dispatchers when numba is installed; their
``stats.cache_hits``/``cache_misses`` tell whether a process loaded or compiled them)."""


def _pick(name: str, B: int):
    serial, parallel = _KERNELS[name]
    return parallel if B >= PARALLEL_MIN_WORLDS else serial


def step_consts(w) -> StepConsts:
    """The :class:`StepConsts` of world ``w``, packed once (cached on the world)."""
    if getattr(w, "_step_consts", None) is None:
        p = w.params
        n = np.ones(w.N)
        cols = {"rho": p.rho, "m": p.m, "l": p.l, "J": p.J, "M": p.M, "k": p.k, "L": p.L,
                "mu_bar": p.mu_bar, "G": w.G, "kappa": w.kappa, "d": p.d,
                "v_limit": w.v_limit, "omega_limit": w.omega_limit}
        vp = np.stack([np.asarray(cols[name], float) * n for name in VP_COLUMNS], axis=-1)
        sens = np.stack([w.noise_radius, w.noise_std, w.noise_clip, w.quant, w.dropout, w.R],
                        axis=-1).astype(float)
        wt = w.weights
        w._step_consts = StepConsts(
            vp=np.ascontiguousarray(vp), sens=np.ascontiguousarray(sens),
            lag_lo=np.ascontiguousarray(w._lag_lo, dtype=np.int64),
            lag_frac=np.ascontiguousarray(w._lag_frac, dtype=float),
            max_drops=np.ascontiguousarray(w.max_drops, dtype=np.int64),
            gain_r=w.gain_r, gain_R=w.gain_R, gain_h=w.gain_h, gain_K=w.gain_K,
            not_self=w.not_self, diam=w.diam, rule=RULE_IDS[w.rule], dt=float(w.dt),
            substeps=int(w.substeps), arena=float(w.bounds["arena"]),
            weights=np.array([wt.tracking, wt.effort, wt.safety, wt.contact], dtype=float),
            eta=np.ascontiguousarray(w.speed_bounds, dtype=float),
            moving=np.ascontiguousarray(w.kind == 1, dtype=float),
            cooperative=np.ascontiguousarray(w.cooperative, dtype=np.bool_))
    return w._step_consts


def step_filter(w) -> tuple:
    """The :class:`StepFilter` of world ``w``'s filter as a plain tuple (cached on the world
    and on the filter's options, which are read at every step)."""
    f = w.filter
    cached = w.__dict__.get("_step_filter")
    if type(f) is CBFQPFilter:
        key = (f, f.gamma, f.boundary_layer, f.robust, f.safety_distance)
    else:
        if cached is not None and cached[0] is None:
            return cached[1]
        key = None
    if cached is not None and cached[0] == key:
        return cached[1]
    if key is None:
        fc = (FILTER_IDS["avoidance"], 0.0, 1.0, 0.0, np.zeros((w.N, w.E)))
    else:
        f.check_options()  # options changed on the instance are checked as at construction
        fc = (FILTER_IDS["cbf"], float(f.gamma), float(f.boundary_layer), float(f.robust),
              np.ascontiguousarray(f.distances(w.gain_r, w.Delta, w.Delta_hold,
                                               clearance(w.L * np.ones(w.N), 0.5 * w.diam)),
                                   dtype=float))
    w.__dict__["_step_filter"] = (key, fc)
    return fc


_CONST_FLOATS = ("vp", "sens", "lag_frac", "gain_r", "gain_R", "gain_h", "gain_K", "diam",
                 "weights", "eta", "moving")
_CONST_INTS = ("lag_lo", "max_drops")
_CONST_BOOLS = ("not_self", "cooperative")
N_VP, N_SENS = len(VP_COLUMNS), 6


def _consts_tuple(w) -> tuple:
    """:func:`step_consts` as the kernel takes them (cached on the world): its arrays flattened
    into one float, one int and one bool array in :class:`StepConsts`' field order, then
    ``rule, dt, substeps, arena`` (each array argument costs the call ~0.1 µs;
    :func:`_unpack_consts` takes them apart inside the kernel)."""
    if getattr(w, "_step_consts_tuple", None) is None:
        c = step_consts(w)

        def flat(names, dtype):
            return np.ascontiguousarray(np.concatenate(
                [np.ravel(getattr(c, k)).astype(dtype) for k in names]))

        w._step_consts_tuple = (flat(_CONST_FLOATS, np.float64), flat(_CONST_INTS, np.int64),
                                flat(_CONST_BOOLS, np.bool_), c.rule, c.dt, c.substeps, c.arena)
    return w._step_consts_tuple


@_inner
def _unpack_consts(c, N, E):
    """The :class:`StepConsts` fields (views) of :func:`_consts_tuple`'s packed arrays."""
    cf, ci, cb, rule, dt, substeps, arena = c
    o = 0
    vp = cf[o:o + N * N_VP].reshape((N, N_VP))
    o += N * N_VP
    sens = cf[o:o + N * N_SENS].reshape((N, N_SENS))
    o += N * N_SENS
    lag_frac = cf[o:o + N]
    o += N
    gr = cf[o:o + N * E].reshape((N, E))
    gR = cf[o + N * E:o + 2 * N * E].reshape((N, E))
    gh = cf[o + 2 * N * E:o + 3 * N * E].reshape((N, E))
    gK = cf[o + 3 * N * E:o + 4 * N * E].reshape((N, E))
    o += 4 * N * E
    diam = cf[o:o + E]
    weights = cf[o + E:o + E + 4]
    eta = cf[o + E + 4:o + 2 * E + 4]
    moving = cf[o + 2 * E + 4:o + 3 * E + 4]
    not_self = cb[0:N * E].reshape((N, E))
    return (vp, sens, ci[0:N], lag_frac, ci[N:2 * N], gr, gR, gh, gK, not_self, diam, rule,
            dt, substeps, arena, weights, eta, moving, cb[N * E:N * E + E])


def world_step(w, action, draws, flags, layout=None):
    """The compiled :meth:`World.step` of validated arguments (``action`` C-contiguous float64
    ``(B, N, 2)``, ``flags`` the world's
    :class:`~unicycle_env.world.StepFlags`); updates ``w`` in place and returns the kernel's
    fresh output arrays ``out_f`` ``(B, N, N_FLOAT)`` and ``out_b`` ``(B, N, N_BOOL)`` (named
    columns :data:`FLOAT_COLUMNS`, :data:`BOOL_COLUMNS`; :func:`unpack` names them), the
    number of vehicles whose state is no longer finite, and, with an
    :class:`~unicycle_env.observations.ObservationLayout` of ``w`` whose build may be compiled,
    its observations of the new state (:func:`observe`; else None): for a few worlds in the
    same compiled call."""
    B, N = w.B, w.N
    out_f = np.empty((B, N, N_FLOAT))
    out_b = np.empty((B, N, N_BOOL), dtype=np.bool_)
    on = flags.kernel_on
    # Plain tuples in the field order of StepState and StepControl (numba dispatches on
    # tuples in C; a NamedTuple argument would take its slow typeof path).
    st = (w.state, w.t, w._ref, w.obstacles, w._mover, w.hist, w.est, w.has_est, w.drops,
          w.sensed)
    ctl = (action, flags.kernel_torque, on, on | w.cooperating if _cooperating(w) else on,
           flags.kernel_background, flags.any_on, w.ptr)
    obs = None
    if layout is not None and B < PARALLEL_MIN_WORLDS:
        obs = np.empty((B, N, layout.dim), dtype=np.float32)
        ptr, bad = _STEP_OBSERVE(st, ctl, _consts_tuple(w), step_filter(w), draws, out_f,
                                 out_b, layout._consts, layout._moving, layout.n_neighbours,
                                 obs)
    else:
        ptr, bad = _pick("step", B)(st, ctl, _consts_tuple(w), step_filter(w), draws, out_f,
                                    out_b)
    w.__dict__["ptr"] = ptr  # an int (not a packed constant: World.__setattr__ not needed)
    if layout is not None and obs is None:
        obs = observe(layout)
    return out_f, out_b, bad, obs


def _cooperating(w) -> bool:
    """Whether any vehicle of ``w`` is :attr:`~unicycle_env.world.World.cooperating`: cached
    when the array is assigned (read-only); a copied world's array (writeable again after
    ``copy.deepcopy`` or ``pickle``) is read afresh."""
    coop = w.cooperating
    return bool(coop.any()) if coop.flags.writeable else w._any_cooperating


def unpack(w, out_f, out_b) -> dict:
    """The per-vehicle arrays of :meth:`World.step` from the kernel's columns (views)."""
    return {
        "u_nominal": out_f[:, :, F_UNOM:F_UNOM + 2], "nearest_estimate": out_f[:, :, F_NEAR],
        "action": out_f[:, :, F_ACT:F_ACT + 2], "u": out_f[:, :, F_U:F_U + 2],
        "requested_torques": out_f[:, :, F_REQ:F_REQ + 2], "torques": out_f[:, :, F_TQ:F_TQ + 2],
        "min_distance": out_f[:, :, F_DMIN], "margin": out_f[:, :, F_MARGIN],
        "tracking_error": out_f[:, :, F_TRACK], "shield_active": out_b[:, :, B_ACTIVE],
        "saturated": out_b[:, :, B_SAT], "cost": out_b[:, :, B_COST],
        "contact": out_b[:, :, B_CONTACT], "out_of_arena": out_b[:, :, B_ARENA],
        "overspeed": out_b[:, :, B_SPEED],
        "reward_terms": {"tracking": out_f[:, :, F_REWARD], "effort": out_f[:, :, F_REWARD + 1],
                         "safety": out_f[:, :, F_REWARD + 2],
                         "contact": out_f[:, :, F_REWARD + 3]},
        "shield_diagnostics": _diagnostics(w.filter.diagnostics, out_f)}


DIAGNOSTIC_COLUMNS = {"V": (F_V, False), "slack": (F_SLACK, False),
                      "infeasible": (F_SLACK, True)}
"""The built-in filters' diagnostics in the kernel's float columns: ``name: (column,
positive)``, ``positive`` for a flag that is 1.0 where the column is > 0 (``infeasible``: the
CBF-QP needed slack)."""


def _diagnostics(names, out_f) -> dict:
    """The filter's declared diagnostics from the kernel's columns (:data:`DIAGNOSTIC_COLUMNS`)."""
    out = {}
    for name in names:
        col, positive = DIAGNOSTIC_COLUMNS[name]
        out[name] = (out_f[:, :, col] > 0).astype(float) if positive else out_f[:, :, col]
    return out


def observe(layout) -> np.ndarray:
    """The compiled :meth:`ObservationLayout.build`."""
    w = layout.world
    out = np.empty((w.B, w.N, layout.dim), dtype=np.float32)
    _pick("observe", w.B)(w.state, w.t, w._ref, layout._consts, w.est, w.sensed,
                       layout._moving, layout.n_neighbours, out)
    return out

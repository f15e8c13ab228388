"""The compiled stages (numba): the same signatures as the numpy stages of :mod:`.stages`.

Used when numba is importable and the world's backend is ``"compiled"`` (the default then;
``UNICYCLE_BACKEND=numpy`` at import, or ``World(..., backend="numpy")``, picks numpy). Every
stage is a per-world function built from the package's own elementwise math (``*_terms`` of
:mod:`unicycle_env.dynamics`, :mod:`unicycle_env.actions`, :mod:`unicycle_env.sensing`,
:mod:`unicycle_env.trajectories`, :mod:`unicycle_env.tracking`, :mod:`unicycle_env.rewards`,
:mod:`unicycle_env.safety.avoidance`, :mod:`unicycle_env.safety.cbf` and
:mod:`unicycle_env.safety.qp2`), compiled for scalars, so no equation is written twice; what the
stages add is plumbing (loops, the selection of the composition rule and of the nearest neighbours,
the QP's candidate order). Tests check every stage against its numpy twin on random inputs.

:func:`run` is the one entry: it runs the stages ``first … last`` of :data:`.consts.STAGES`
for each world of ``idx``, world by world (the stages of one world in one pass, from
:data:`PARALLEL_MIN_WORLDS` worlds on chunks of worlds shared out among the threads). The
world calls it once per step when its filter and noise are built-in (every stage fused), and
otherwise around the Python hook: ``command`` → the filter's ``filter`` → ``actuate …
observe``, or ``… actuate`` → the noise's draws → ``sense … observe``.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import os
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from unicycle_env.safety.avoidance import gamma_c, gradient_terms, law_terms, value_terms
from unicycle_env.safety.base import intervention_terms
from unicycle_env.safety.cbf import barrier_terms, braking_terms, distance_terms
from unicycle_env.safety.qp2 import TOL, line_circle_terms, line_line_terms, three_pieces_terms

from ..actions import disc_scale, disc_to_square_terms, square_to_disc_terms
from ..dynamics import (
    force_torque_terms,
    front_cs_terms,
    front_velocity_cs_terms,
    linearised_cs_terms,
    linearising_cs_terms,
    rhs_terms,
    wheel_terms,
)
from ..rewards import reward_terms
from ..sensing import (
    clip_norm_terms,
    counter_draw_terms,
    counter_stream_terms,
    counter_uniform_terms,
    counter_vehicle_terms,
    disc_noise_terms,
    normal_pair_terms,
    quantize_terms,
)
from ..tracking import g_saturated_terms, law10_terms
from ..trajectories import lissajous_terms
from . import columns as _columns
from . import consts as _consts
from .columns import (
    B_ACTIVE,
    B_ARENA,
    B_CONTACT,
    B_COST,
    B_SAT,
    B_SPEED,
    B_TERM,
    B_UNCERT,
    F_ACT,
    F_DIAG,
    F_DMIN,
    F_INTERV,
    F_MARGIN,
    F_NEAR,
    F_REQ,
    F_REWARD,
    F_RSUM,
    F_TQ,
    F_TRACK,
    F_U,
    F_UFILT,
    F_UNOM,
    F_Z,
    F_ZDOT,
)
from .consts import (
    GRID_CELLS_PER_ENTITY,
    GRID_MIN_ENTITIES,
    O_COS,
    O_ERR,
    O_K,
    O_NB,
    O_OMEGA,
    O_REF_A,
    O_REF_V,
    O_SIN,
    O_V,
    O_VEL,
    RULE_MOST_URGENT,
    VP_D,
    VP_G,
    VP_J,
    VP_K,
    VP_KAPPA,
    VP_L,
    VP_L_AXLE,
    VP_M,
    VP_MU,
    VP_RHO,
    VP_TORQUE,
    VP_VLIM,
    VP_WLIM,
    unpack_consts,
)

__all__ = ["enabled", "available", "run_for", "Runner", "filter_epilogue", "readonly_c",
           "work_arrays",
           "BACKEND", "ENTRY_KERNELS", "COMPILE_HOOKS", "cached", "PARALLEL_MIN_WORLDS",
           "SOURCE_STAMP"]

try:  # pragma: no cover - depends on the installation
    import numba
except ImportError:  # pragma: no cover
    numba = None  # type: ignore[assignment, unused-ignore]  # (the numpy backend only)


BACKEND = os.environ.get("UNICYCLE_BACKEND", "auto").lower()
"""The default backend of a new :class:`~unicycle_env.world.World`: ``"numpy"`` forces the
numpy stages; anything else uses the compiled ones when numba is installed. Read from the
environment variable ``UNICYCLE_BACKEND`` at import; a World reads it when it is built."""


def available() -> bool:
    """Whether numba is installed (the compiled stages can run)."""
    return numba is not None


def enabled() -> bool:
    """Whether a World built now uses the compiled stages by default (:data:`BACKEND`)."""
    return numba is not None and BACKEND != "numpy"


# --- compilation and numba's on-disk cache ---------------------------------------------------
# Every kernel is a module-level function: the functions a kernel calls are module globals, not
# closure cells, so numba's cache key (bytecode, signature, CPU) is the same in every process
# and a fresh process (a subprocess env, a Ray worker) loads the kernels instead of compiling
# them. Only the entry kernels, the ones called from Python, are cached; the functions they call
# are compiled into them. numba checks a cached kernel against its own source file only, so
# every entry kernel is stamped with the contents of all the files its code comes from: an edit
# of any of them recompiles, and the cache holds one entry per kernel and signature.

_SOURCES = sorted({cast(str, inspect.getsourcefile(f)) for f in (
    rhs_terms, reward_terms, disc_to_square_terms, clip_norm_terms, lissajous_terms,
    g_saturated_terms, gradient_terms, barrier_terms, line_circle_terms, intervention_terms,
    counter_uniform_terms)}
    | {__file__, _columns.__file__, _consts.__file__})
SOURCE_STAMP = hashlib.sha256(b"".join(Path(f).read_bytes() for f in _SOURCES)).digest()
"""sha256 of the source files of the kernels' code (this file, the column and constant
layouts and the ``*_terms`` modules): the freshness stamp of every cached kernel."""


def _inner(fn):
    """A function the kernels call, compiled into them (identity without numba)."""
    return fn if numba is None else numba.njit(error_model="numpy")(fn)


def _stage(fn):
    """A stage of :func:`_run`, inlined into it (identity without numba)."""
    return fn if numba is None else numba.njit(error_model="numpy", inline="always")(fn)


_UNCACHED = False  # set when numba could not cache a kernel (warned once)


def _cache_index(dispatcher: Any) -> Any:
    """numba's on-disk index of a dispatcher's cache, or None (no numba, no cache folder)."""
    return getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)


def _entry(fn: Callable[..., Any], parallel: bool = False,
           calls: dict[str, Any] | None = None, nrt: bool = True) -> Any:
    """A kernel called from Python, cached on disk under :data:`SOURCE_STAMP`. The parallel
    variant of a function is a copy under another name (``<name>_parallel``): numba's cache key
    does not hold the compile options, so the two would otherwise share one entry. ``calls``:
    module globals that this kernel resolves to other functions (its copy of ``fn`` sees them
    instead); ``nrt=False``: compiled without numba's runtime (no reference counts, cheaper
    unboxing of the arguments; the kernel must allocate nothing)."""
    if numba is None:
        return fn
    runtime: dict[str, Any] = {"_nrt": nrt}  # (numba's own option, not in its stubs)
    if parallel or calls:
        fn = types.FunctionType(fn.__code__, {**fn.__globals__, **(calls or {})},
                                fn.__name__ + ("_parallel" if parallel else ""),
                                fn.__defaults__, fn.__closure__)
        fn.__qualname__ += "_parallel" if parallel else ""
    try:
        d = numba.njit(cache=True, parallel=parallel, error_model="numpy", **runtime)(fn)
    except RuntimeError:  # no writable cache folder (numba: "no locator available")
        global _UNCACHED
        if not _UNCACHED:
            _UNCACHED = True
            warnings.warn("numba finds no writable cache folder: the kernels are compiled in "
                          "every process (tens of seconds at its first step); set "
                          "NUMBA_CACHE_DIR to a writable folder", RuntimeWarning, stacklevel=2)
        return numba.njit(parallel=parallel, error_model="numpy", **runtime)(fn)
    index = _cache_index(d)
    if index is not None and hasattr(index, "_source_stamp"):
        index._source_stamp = SOURCE_STAMP
    return d


_unpack = _inner(unpack_consts)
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


# The exact two-variable QP of :mod:`unicycle_env.safety.qp2` for one program, compiled: the same
# candidates (the faces of the feasible set, then the smallest uniform slack) from the same
# elementwise primitives, in the same order, so it equals :func:`unicycle_env.safety.qp2.solve`.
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
    """``(x, y, feasible)`` of :func:`unicycle_env.safety.qp2.project` (rows already
    unit-scaled)."""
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
    """:func:`unicycle_env.safety.qp2.min_slack` and its minimiser ``(s, x, y)`` (rows
    unit-scaled)."""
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
    """``(x, y, slack)`` of :func:`unicycle_env.safety.qp2.solve`, with the same scalings in the
    same order (at the smallest slack the relaxed set is a point, whose position moves as the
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


# The CBF-QP filter (:class:`unicycle_env.safety.cbf.CBFQPFilter`) of one vehicle, compiled from the
# same :func:`~unicycle_env.safety.cbf.braking_terms`,
# :func:`~unicycle_env.safety.cbf.barrier_terms` and QP.
_brake, _barrier = _inner(braking_terms), _inner(barrier_terms)
_distance = _inner(distance_terms)


@_inner
def _cbf_one(ux, uy, rel, vx, vy, sensed, R, D, eps, gamma, robust, mu, k, eta, moving, coop,
             n, ax, ay, bb, mk, wb):
    """``(active, u_x, u_y, slack)`` for the input u° (within the disc) of one vehicle, from
    its first ``n`` slots (per slot: ``rel`` z − ẑ, R, D, the entity's speed bound, whether it
    moves, whether it cooperates)."""
    K = 0  # the applying constraints, compacted in slot (= entity) order (the QP's order)
    for s in range(n):
        if not sensed[s] or not np.hypot(rel[s, 0], rel[s, 1]) < R[s]:
            continue
        a, beta, w = _brake(mu, k, eta[s], moving[s], coop[s], robust)
        ax[K], ay[K], bb[K], _ = _barrier(rel[s, 0], rel[s, 1], vx, vy, D[s], eps, a, beta,
                                          w, k, gamma)
        mk[K] = True
        K += 1
    if K == 0:
        return False, ux, uy, 0.0
    x, y, s_ = _qp_solve(ux, uy, ax, ay, bb, mk, mu, K, wb)
    if s_ > 0 or x != ux or y != uy:  # the program changed u°
        return True, x, y, s_
    return False, ux, uy, 0.0


_rewards = _inner(reward_terms)
# (the heading's cosine and sine come from the world's row of them: see _headings)
_front, _lin = _inner(front_cs_terms), _inner(linearising_cs_terms)
_lin_inv, _fvel = _inner(linearised_cs_terms), _inner(front_velocity_cs_terms)
_wheel, _ft = _inner(wheel_terms), _inner(force_torque_terms)
_s2d, _d2s = _inner(square_to_disc_terms), _inner(disc_to_square_terms)
_liss, _gsat, _law10 = _inner(lissajous_terms), _inner(g_saturated_terms), _inner(law10_terms)
_dnoise, _cnoise = _inner(disc_noise_terms), _inner(clip_norm_terms)
_quant = _inner(quantize_terms)
# the draws' chain in its three links (the world's and the vehicle's once, then each draw)
_stream, _vehicle = _inner(counter_stream_terms), _inner(counter_vehicle_terms)
_draw, _normal = _inner(counter_draw_terms), _inner(normal_pair_terms)


@_inner
def _clip1(a):
    return min(max(a, -1.0), 1.0)


@_stage
def _nominal(x, c, s, a1, a2, tq, mu, M, rho, m, J, l, k, L):
    """u^o of an action: accelerations radially onto the disc, torques ``a·M`` through the
    inverses of (2) and (5) (:func:`.stages.nominal_inputs`; ``c, s``: cos φ, sin φ)."""
    if tq:
        f, tau = _ft(x[3], x[4], a1 * M, a2 * M, rho, m, J, l, k)
        return _lin_inv(c, s, x[3], x[4], f, tau, L)
    d1, d2 = _s2d(a1, a2)
    return mu * d1, mu * d2


# --- the stages of one world ----------------------------------------------------------------
@_stage
def _headings(b, state, trig):
    """``trig[i] = (cos φ_i, sin φ_i)`` of world ``b``'s vehicles [-]: computed once a state, for
    every stage that needs (4), ż or (5) (the same numbers as ``np.cos``/``np.sin`` of φ there)."""
    for i in range(state.shape[1]):
        phi = state[b, i, 2]
        trig[i, 0], trig[i, 1] = np.cos(phi), np.sin(phi)


@_stage
def _command(b, state, t, ref, est, sensed, action, torque, background, vp, nb, moving, gh,
             gR, covered, conflict, coop, assumed, eta, hist, ptr, on, any_on, rule, out_f,
             out_b, own, trig):
    """Stage 0 of world ``b``: the action (clipped; law (10) for the scripted vehicles), u^o,
    u^o on the disc as the filter's default output, z, ż, the nearest estimate, the period
    outside the certificate (:func:`.stages.uncertified_periods`); the filter's outputs
    cleared. ``own``: N flags of scratch (the period's own flags, before a cooperative pair's);
    ``trig``: the headings' cosines and sines (:func:`_headings`)."""
    N, C = est.shape[1], est.shape[2]
    on_row = on[b % on.shape[0]]
    n_diag = out_f.shape[2] - F_DIAG
    for i in range(N):
        rho, m, l, J, M, k = (vp[i, VP_RHO], vp[i, VP_M], vp[i, VP_L_AXLE], vp[i, VP_J],
                              vp[i, VP_TORQUE], vp[i, VP_K])
        L, mu, G, kap = vp[i, VP_L], vp[i, VP_MU], vp[i, VP_G], vp[i, VP_KAPPA]
        x = state[b, i]
        c_, s_ = trig[i, 0], trig[i, 1]
        zx, zy = _front(x[0], x[1], c_, s_, L)
        a1, a2 = _clip1(action[b, i, 0]), _clip1(action[b, i, 1])
        if background[i]:
            zd1, vd1, ad1 = _liss(t[b], ref[b, i, 0, 0], ref[b, i, 1, 0], ref[b, i, 2, 0],
                                  ref[b, i, 3, 0])
            zd2, vd2, ad2 = _liss(t[b], ref[b, i, 0, 1], ref[b, i, 1, 1], ref[b, i, 2, 1],
                                  ref[b, i, 3, 1])
            g1, g2 = _gsat(zx - zd1, zy - zd2, kap, G)
            u1, u2 = _law10(ad1, vd1, k, g1), _law10(ad2, vd2, k, g2)
            f = _scale(np.sqrt(u1 * u1 + u2 * u2), mu)
            a1, a2 = _d2s((u1 * f) / mu, (u2 * f) / mu)
            a1, a2 = _clip1(a1), _clip1(a2)
        un1, un2 = _nominal(x, c_, s_, a1, a2, torque[i], mu, M, rho, m, J, l, k, L)
        f = _scale(np.sqrt(un1 * un1 + un2 * un2), mu)
        row = out_f[b, i]
        row[F_ACT], row[F_ACT + 1] = a1, a2
        row[F_UNOM], row[F_UNOM + 1] = un1, un2
        row[F_UFILT], row[F_UFILT + 1] = un1 * f, un2 * f
        row[F_Z], row[F_Z + 1] = zx, zy
        row[F_ZDOT], row[F_ZDOT + 1] = _fvel(c_, s_, x[3], x[4], L)
        nearest = np.inf
        n_in, n_reach, critical, bare = 0, 0, False, False
        for s in range(C):
            if sensed[b, i, s]:
                e = nb[b, i, s]
                rx, ry = zx - est[b, i, s, 0], zy - est[b, i, s, 1]
                d = np.sqrt(rx * rx + ry * ry)
                nearest = min(nearest, d)
                kd = int(moving[e])
                n_in += 1
                n_reach += 1 if d <= (gh[i, kd] if rule == RULE_MOST_URGENT else gR[i, kd]) else 0
                tx, ty = zx - hist[b, ptr, e, 0], zy - hist[b, ptr, e, 1]
                critical = critical or np.sqrt(tx * tx + ty * ty) <= conflict[i, kd]
                bare = bare or not covered[i, kd]
                if kd == 1:  # faster than the design assumes: a vehicle's |v|, a mover's bound
                    fast = abs(state[b, e, 3]) if e < N else eta[e]
                    bare = bare or fast > assumed[i] * (1.0 + 1e-9)
        row[F_NEAR] = nearest
        out_b[b, i, B_UNCERT] = (bare or (critical and n_reach > 1)
                                 or (n_in > 0 and not (any_on and on_row[i])))
        for j in range(n_diag):
            row[F_DIAG + j] = 0.0
        out_b[b, i, B_ACTIVE] = False
    # A cooperative pair (Theorem 4.2) also needs the partner inside (S) while it is critical.
    any_coop = False
    for i in range(N):
        own[i] = out_b[b, i, B_UNCERT]
        any_coop = any_coop or coop[i]
    for i in range(N if any_coop else 0):
        if not coop[i] or own[i]:
            continue
        zx, zy = out_f[b, i, F_Z], out_f[b, i, F_Z + 1]
        for s in range(C):
            e = nb[b, i, s]
            if sensed[b, i, s] and e < N and own[e]:
                tx, ty = zx - hist[b, ptr, e, 0], zy - hist[b, ptr, e, 1]
                if np.sqrt(tx * tx + ty * ty) <= conflict[i, 1]:
                    out_b[b, i, B_UNCERT] = True


@_stage
def _filter(b, nb, est, sensed, on, vp, gr, gR, gh, gK, rule, diam, eta, moving, cooperative,
            fc, out_f, out_b, rel, values, slot, qx, qy, qb, qm, qw):
    """Stage 1 of world ``b``: the built-in filter ``fc`` (:data:`.consts.FILTER_IDS`) on the
    disc-bounded u^o of every vehicle switched on, against its sensed slots; where it acts,
    its u and the flag. ``slot`` ``(8, C)`` scratch: the slots' r, R, h, K_a, η_e, moving,
    cooperating, D."""
    N, C = est.shape[1], est.shape[2]
    fkind, fgamma, feps, frobust, fsd, fdelta = fc
    on_row = on[b % on.shape[0]]
    for i in range(N):
        if not on_row[i]:
            continue
        row = out_f[b, i]
        mu, k = vp[i, VP_MU], vp[i, VP_K]
        zx, zy = row[F_Z], row[F_Z + 1]
        n = 0
        for s in range(C):  # the sensed entities fill the first slots
            e = nb[b, i, s]
            if e < 0:
                break
            n += 1
            kd = int(moving[e])
            rel[s, 0], rel[s, 1] = zx - est[b, i, s, 0], zy - est[b, i, s, 1]
            values[s] = 0.0
            slot[0, s], slot[1, s] = gr[i, kd], gR[i, kd]
            slot[2, s], slot[3, s] = gh[i, kd], gK[i, kd]
            if fkind == 1:
                slot[4, s], slot[5, s] = eta[e], moving[e]
                slot[6, s] = 1.0 if (e < N and on_row[e] and cooperative[e]) else 0.0
                clear = (vp[i, VP_L] + 0.5 * vp[i, VP_D]) + 0.5 * diam[e]
                slot[7, s] = _distance(gr[i, kd], fdelta[i, kd, 0], fdelta[i, kd, 1], clear,
                                       fsd, frobust)
        u1, u2 = row[F_UFILT], row[F_UFILT + 1]
        if n == 0:
            if fkind == 0:
                row[F_DIAG] = 0.0
            else:
                row[F_DIAG] = row[F_DIAG + 1] = 0.0
            continue
        if fkind == 0:
            active, us1, us2 = _shield_one(u1, u2, rel[:n], sensed[b, i, :n], slot[0, :n],
                                           slot[1, :n], slot[2, :n], slot[3, :n], mu, rule,
                                           values[:n])
            vmax = 0.0
            for s in range(n):
                vmax = max(vmax, values[s])
            row[F_DIAG] = vmax
        else:
            active, us1, us2, slack = _cbf_one(
                u1, u2, rel, row[F_ZDOT], row[F_ZDOT + 1], sensed[b, i], slot[1], slot[7],
                feps, fgamma, frobust, mu, k, slot[4], slot[5], slot[6], n, qx, qy, qb, qm, qw)
            if active:  # onto the disc, as the world does with any filter's u
                g = _scale(np.sqrt(us1 * us1 + us2 * us2), mu)
                us1, us2 = us1 * g, us2 * g
            row[F_DIAG] = 1.0 if slack > 0 else 0.0
            row[F_DIAG + 1] = slack
        if active:
            row[F_UFILT], row[F_UFILT + 1] = us1, us2
            out_b[b, i, B_ACTIVE] = True


@_stage
def _actuate(b, state, t, tick, obst, mover, hist, torque, on, any_on, vp, dt, substeps, p,
             out_f, out_b, trig):
    """Stage 2 of world ``b``: the filtered input back to an action where the filter acted (a
    torque action beyond the disc is bounded even where it did not), the wheel torques,
    saturation, RK4 of (1) under the torque hold, the time, the centres into the history slot
    ``p``; ``trig`` (:func:`_headings`) of the state before the step, then of the state after
    it. Returns the number of vehicles whose state is no longer finite."""
    N = state.shape[1]
    h_ = dt / substeps
    on_row = on[b % on.shape[0]]
    for i in range(N):
        rho, m, l, J, M, k = (vp[i, VP_RHO], vp[i, VP_M], vp[i, VP_L_AXLE], vp[i, VP_J],
                              vp[i, VP_TORQUE], vp[i, VP_K])
        L, mu = vp[i, VP_L], vp[i, VP_MU]
        x = state[b, i]
        row = out_f[b, i]
        a1, a2 = row[F_ACT], row[F_ACT + 1]
        un1, un2 = row[F_UNOM], row[F_UNOM + 1]
        tq = torque[i]
        on_i = any_on and on_row[i]
        active = out_b[b, i, B_ACTIVE] and on_i  # the filter acts only where it is on
        rq1 = rq2 = np.nan  # the filter's torque request (torque actions)
        if on_i:
            f = _scale(np.sqrt(un1 * un1 + un2 * un2), mu)
            if not active and tq and f < 1.0:  # bounded torque request (Lemma 2.1)
                active = True  # u_filtered holds u^o on the disc
            if active:
                us1, us2 = row[F_UFILT], row[F_UFILT + 1]
                if tq:
                    f4, tau4 = _lin(trig[i, 0], trig[i, 1], x[3], x[4], us1, us2, L)
                    rq1, rq2 = _wheel(x[3], x[4], f4, tau4, rho, m, J, l, k)
                    a1, a2 = rq1 / M, rq2 / M
                else:
                    a1, a2 = _d2s(us1 / mu, us2 / mu)
                a1, a2 = _clip1(a1), _clip1(a2)
        out_b[b, i, B_ACTIVE] = active
        row[F_ACT], row[F_ACT + 1] = a1, a2
        u1, u2 = _nominal(x, trig[i, 0], trig[i, 1], a1, a2, tq, mu, M, rho, m, J, l, k, L)
        row[F_U], row[F_U + 1] = u1, u2
        row[F_INTERV] = _interv(u1 - un1, u2 - un2)
        if tq:
            tl, tr = a1 * M, a2 * M
        else:
            f5, tau5 = _lin(trig[i, 0], trig[i, 1], x[3], x[4], u1, u2, L)
            tl, tr = _wheel(x[3], x[4], f5, tau5, rho, m, J, l, k)
        if active and tq:  # the filter's request, which clipping the action hides
            row[F_REQ], row[F_REQ + 1] = rq1, rq2
        else:
            row[F_REQ], row[F_REQ + 1] = tl, tr
        row[F_TQ], row[F_TQ + 1] = min(max(tl, -M), M), min(max(tr, -M), M)
        # saturated: a request beyond ±M (not the round trip through the action)
        out_b[b, i, B_SAT] = abs(row[F_REQ]) > M or abs(row[F_REQ + 1]) > M
    bad = 0
    for i in range(N):
        al, ar = out_f[b, i, F_TQ], out_f[b, i, F_TQ + 1]
        s0, s1, s2, s3, s4 = _rk4_one(state[b, i, 0], state[b, i, 1], state[b, i, 2],
                                      state[b, i, 3], state[b, i, 4], al, ar, vp[i, VP_RHO],
                                      vp[i, VP_M], vp[i, VP_L_AXLE], vp[i, VP_J], h_, substeps)
        state[b, i, 0], state[b, i, 1], state[b, i, 2] = s0, s1, s2
        state[b, i, 3], state[b, i, 4] = s3, s4
        if not (np.isfinite(s0) and np.isfinite(s1) and np.isfinite(s2) and np.isfinite(s3)
                and np.isfinite(s4)):
            bad += 1
    _headings(b, state, trig)
    t[b] = t[b] + dt
    tick[b] = tick[b] + 1
    Mo = obst.shape[1]
    for i in range(N):
        hist[b, p, i, 0], hist[b, p, i, 1] = state[b, i, 0], state[b, i, 1]
    for j in range(Mo):
        hist[b, p, N + j, 0], hist[b, p, N + j, 1] = obst[b, j, 0], obst[b, j, 1]
    for j in range(mover.shape[1]):
        for ax in range(2):
            z_, _, _ = _liss(t[b], mover[b, j, 0, ax], mover[b, j, 1, ax], mover[b, j, 2, ax],
                             mover[b, j, 3, ax])
            hist[b, p, N + Mo + j, ax] = z_
    return bad


@_stage
def _visit(b, i, c, cstart, citems, hist, p, lo, hi, fr, zx, zy, x0, y0, Ri, di, gr_i0,
           gr_i1, diam, moving, cand, n, dmin, margin, cost, contact):
    """The entities of grid cell ``c`` against vehicle i (the search stage's inner loop)."""
    for t_ in range(cstart[c], cstart[c + 1]):
        e = citems[t_]
        if e == i:
            continue
        px, py = hist[b, p, e, 0], hist[b, p, e, 1]
        ox, oy = zx - px, zy - py
        dist = np.sqrt(ox * ox + oy * oy)
        dmin = dist if (dist < dmin or dist != dist) else dmin  # (a NaN stays: np.minimum)
        r_ie = gr_i1 if moving[e] > 0.5 else gr_i0
        gap = dist - r_ie
        margin = gap if (gap < margin or gap != gap) else margin
        if dist < r_ie:
            cost = True
        bx, by = x0 - px, y0 - py
        if np.sqrt(bx * bx + by * by) < 0.5 * (di + diam[e]):
            contact = True
        # the gate: the delayed noise-free centre within R (see the world's docstring)
        m1 = (1.0 - fr) * hist[b, lo, e, 0] + fr * hist[b, hi, e, 0]
        m2 = (1.0 - fr) * hist[b, lo, e, 1] + fr * hist[b, hi, e, 1]
        sx, sy = zx - m1, zy - m2
        if np.sqrt(sx * sx + sy * sy) <= Ri:
            cand[n] = e
            n += 1
    return n, dmin, margin, cost, contact


@_inner
def _sort_ints(a, n):
    """``a[:n]`` sorted in place (distinct ints: any sort gives the same order): insertion sort
    for a few, heapsort beyond; allocates nothing (the kernels run without numba's runtime)."""
    if n <= 16:
        for j in range(1, n):
            v = a[j]
            k = j - 1
            while k >= 0 and a[k] > v:
                a[k + 1] = a[k]
                k -= 1
            a[k + 1] = v
        return
    for start in range(n // 2 - 1, -1, -1):  # heapify, then pop the largest to the end
        _sift(a, start, n)
    for end in range(n - 1, 0, -1):
        a[0], a[end] = a[end], a[0]
        _sift(a, 0, end)


@_inner
def _sift(a, root, n):
    """Sift ``a[root]`` down the max-heap ``a[:n]`` (:func:`_sort_ints`)."""
    while True:
        child = 2 * root + 1
        if child >= n:
            return
        if child + 1 < n and a[child + 1] > a[child]:
            child += 1
        if a[root] >= a[child]:
            return
        a[root], a[child] = a[child], a[root]
        root = child


@_inner
def _cell_of(v, lo, cell, n):
    """The cell of coordinate v (outside the box, or not finite: an edge cell)."""
    c = np.floor((v - lo) / cell)
    if not c >= 0.0:  # below the box (or NaN)
        return 0
    if c >= n - 1:
        return n - 1
    return int(c)


def _grid_cells_max(E: int) -> int:
    """The most cells the search's grid of ``E`` entities can have: its cell is at least
    ``ext / side`` with ``side = ceil(sqrt(GRID_CELLS_PER_ENTITY·E))``, so at most ``side + 1``
    cells a row (one more for rounding)."""
    side = math.ceil(math.sqrt(GRID_CELLS_PER_ENTITY * max(E, 1)))
    return (side + 2) * (side + 2)


@_stage
def _search(b, state, hist, nxt, over, vp, sens, lag_lo, lag_frac, lag_group, lag_rep, gr,
            diam, moving, reach_c, grid, p, out_f, out_b, zf, shift, gate, cand, cstart, citems,
            cfill, trig):
    """Stage 3 of world ``b`` (:func:`.stages._search`): the grid of the present centres, then
    per vehicle the rings of cells around its front point until every entity that can matter
    was seen; the new sensed sets (entity order) into ``nxt``, the measurements into the
    columns; ``over[b]`` the largest set beyond the C slots (its vehicle's row not written).
    ``cstart``, ``citems``, ``cfill``: the cell lists' work arrays (:func:`_grid_cells_max`
    + 1, E and :func:`_grid_cells_max` entries)."""
    N, E, H, C = state.shape[1], hist.shape[2], hist.shape[1], nxt.shape[2]
    lox = loy = np.inf  # the box of the front points (entities beyond: its edge cells)
    hix = hiy = -np.inf
    for i in range(N):
        x = state[b, i]
        zx, zy = _front(x[0], x[1], trig[i, 0], trig[i, 1], vp[i, VP_L])
        zf[i, 0], zf[i, 1] = zx, zy
        lox, loy, hix, hiy = min(lox, zx), min(loy, zy), max(hix, zx), max(hiy, zy)
    # a world of at most GRID_MIN_ENTITIES entities is one cell: every entity is seen at
    # ring 0, so neither the delayed centres' shifts nor the gates that size the cells matter
    single = not grid or E <= GRID_MIN_ENTITIES
    for g in range(0 if single else lag_rep.shape[0]):  # how far the delayed centres lie
        j = lag_rep[g]                                    # from the present
        lo, hi, fr = (p - lag_lo[j]) % H, (p - lag_lo[j] - 1) % H, lag_frac[j]
        d = 0.0
        for e in range(E):
            m1 = (1.0 - fr) * hist[b, lo, e, 0] + fr * hist[b, hi, e, 0]
            m2 = (1.0 - fr) * hist[b, lo, e, 1] + fr * hist[b, hi, e, 1]
            dx, dy = hist[b, p, e, 0] - m1, hist[b, p, e, 1] - m2
            d = max(d, np.sqrt(dx * dx + dy * dy))
        shift[g] = d
    rad = 0.0
    for i in range(0 if single else N):
        gi = sens[i, 5] + shift[lag_group[i]]
        gi = gi + 1e-9 * (1.0 + gi + max(abs(zf[i, 0]), abs(zf[i, 1])))
        gate[i] = max(gi, reach_c[i])
        rad = max(rad, gate[i])
    ext = max(hix - lox, hiy - loy)
    eps = 1e-9 * (1.0 + ext + max(abs(lox), abs(loy)) + max(abs(hix), abs(hiy)))
    side = np.ceil(np.sqrt(GRID_CELLS_PER_ENTITY * max(E, 1)))
    cell = max(max(rad, ext / side), 1e-9)
    if not single and np.isfinite(ext) and np.isfinite(cell):
        nx, ny = int(np.floor((hix - lox) / cell)) + 1, int(np.floor((hiy - loy) / cell)) + 1
    else:
        nx = ny = 1
    ncell = nx * ny
    cstart[0] = 0  # cell lists: a counting sort by cell (one cell: the entities in order)
    if ncell == 1:
        cstart[1] = E
        for e in range(E):
            citems[e] = e
    else:
        for c in range(ncell):
            cstart[c + 1] = 0
        for e in range(E):
            c = (_cell_of(hist[b, p, e, 0], lox, cell, nx) * ny
                 + _cell_of(hist[b, p, e, 1], loy, cell, ny))
            cstart[c + 1] += 1
        for c in range(ncell):
            cstart[c + 1] += cstart[c]
            cfill[c] = cstart[c]
        for e in range(E):  # in entity order within each cell
            c = (_cell_of(hist[b, p, e, 0], lox, cell, nx) * ny
                 + _cell_of(hist[b, p, e, 1], loy, cell, ny))
            citems[cfill[c]] = e
            cfill[c] += 1
    kmax = max(nx, ny)
    over[b] = 0
    for i in range(N):
        zx, zy = zf[i, 0], zf[i, 1]
        x0, y0 = state[b, i, 0], state[b, i, 1]
        jx, jy = _cell_of(zx, lox, cell, nx), _cell_of(zy, loy, cell, ny)
        lo, hi, fr = (p - lag_lo[i]) % H, (p - lag_lo[i] - 1) % H, lag_frac[i]
        Ri, di, g0, g1 = sens[i, 5], vp[i, VP_D], gr[i, 0], gr[i, 1]
        rmax = max(g0, g1)
        dmin = margin = np.inf
        cost = contact = False
        n = 0
        k = 0
        while True:
            if k == 0:
                n, dmin, margin, cost, contact = _visit(
                    b, i, jx * ny + jy, cstart, citems, hist, p, lo, hi, fr, zx, zy, x0, y0, Ri,
                    di, g0, g1, diam, moving, cand, n, dmin, margin, cost, contact)
            else:
                for dx in range(-k, k + 1):
                    cx = jx + dx
                    if cx < 0 or cx >= nx:
                        continue
                    step = 1 if (dx == -k or dx == k) else 2 * k
                    for dy in range(-k, k + 1, step):
                        cy = jy + dy
                        if cy < 0 or cy >= ny:
                            continue
                        n, dmin, margin, cost, contact = _visit(
                            b, i, cx * ny + cy, cstart, citems, hist, p, lo, hi, fr, zx, zy,
                            x0, y0, Ri, di, g0, g1, diam, moving, cand, n, dmin, margin, cost,
                            contact)
            if ncell == 1:  # (every entity seen)
                break
            lb = k * cell - eps  # the entities beyond ring k lie at least this far from z
            if lb >= max(max(gate[i], dmin), margin + rmax) or k >= kmax:
                break
            k += 1
        if ncell > 1:  # the set in entity order (one cell lists the entities in order)
            _sort_ints(cand, n)
        if n > C:
            over[b] = max(over[b], n)
        else:
            for s in range(n):
                nxt[b, i, s] = cand[s]
            for s in range(n, C):
                nxt[b, i, s] = -1
        row = out_f[b, i]
        row[F_DMIN], row[F_MARGIN] = dmin, margin
        out_b[b, i, B_COST], out_b[b, i, B_CONTACT] = cost, contact


@_inner
def _sense(q, b, state, t, tick, key, ref, hist, nb, est, drops, sensed, nxt, vp, sens, lag_lo,
           lag_frac, max_drops, weights, arena, draws_u, draws_turn, draws_g, draws_drop,
           counter, p, rewards, out_f, out_b, old_id, old_est, old_drops, trig):
    """Stage 4 of world ``b`` (row ``q`` of given draws): each new slot's estimate (the delayed
    centre, the noise of the draws — counter-based with ``counter`` —, quantisation, dropouts
    against the held track of the same entity), then the tracking error, rewards (with
    ``rewards``) and the termination flags."""
    N, C, H = nb.shape[1], nb.shape[2], hist.shape[1]
    if counter:
        disc = gauss = dropping = False
        for i in range(N):
            disc = disc or sens[i, 0] > 0
            gauss = gauss or sens[i, 1] > 0
            dropping = dropping or sens[i, 4] > 0
    else:
        disc, gauss, dropping = draws_u.size > 0, draws_g.size > 0, draws_drop.size > 0
    stream = _stream(key[b], tick[b]) if counter else np.uint64(0)
    for i in range(N):
        L, mu = vp[i, VP_L], vp[i, VP_MU]
        kv = _vehicle(stream, i) if counter else np.uint64(0)
        between = tick[b] % np.int64(sens[i, 6]) != 0  # a held track keeps its estimate
        for s in range(C):
            old_id[s] = nb[b, i, s]
            old_est[s, 0], old_est[s, 1] = est[b, i, s, 0], est[b, i, s, 1]
            old_drops[s] = drops[b, i, s]
        lo, hi, fr = (p - lag_lo[i]) % H, (p - lag_lo[i] - 1) % H, lag_frac[i]
        j = 0
        for s in range(C):
            e = nxt[b, i, s]
            if e < 0:
                nb[b, i, s] = -1
                est[b, i, s, 0] = est[b, i, s, 1] = 0.0
                drops[b, i, s] = 0
                sensed[b, i, s] = False
                continue
            while j < C and old_id[j] >= 0 and old_id[j] < e:
                j += 1
            had = j < C and old_id[j] == e
            m1 = (1.0 - fr) * hist[b, lo, e, 0] + fr * hist[b, hi, e, 0]
            m2 = (1.0 - fr) * hist[b, lo, e, 1] + fr * hist[b, hi, e, 1]
            if disc:
                if counter:
                    u_, tr = _draw(kv, e, 0), _draw(kv, e, 1)
                else:
                    u_, tr = draws_u[q, i, s], draws_turn[q, i, s]
                n1, n2 = _dnoise(sens[i, 0], u_, tr)
                m1, m2 = m1 + n1, m2 + n2
            if gauss:
                if counter:
                    g1, g2 = _normal(_draw(kv, e, 2), _draw(kv, e, 3))
                else:
                    g1, g2 = draws_g[q, i, s, 0], draws_g[q, i, s, 1]
                std = sens[i, 1]
                c1, c2 = _cnoise(g1 * std, g2 * std, sens[i, 2] * std)
                m1, m2 = m1 + c1, m2 + c2
            m1, m2 = _quant(m1, sens[i, 3]), _quant(m2, sens[i, 3])
            fresh = True
            od = old_drops[j] if had else 0
            if dropping:
                dd = _draw(kv, e, 4) if counter else draws_drop[q, i, s]
                fresh = (not (dd < sens[i, 4])) or od >= max_drops[i] or not had
            held = between and had
            nb[b, i, s] = e
            sensed[b, i, s] = True
            if fresh and not held:
                est[b, i, s, 0], est[b, i, s, 1] = m1, m2
                drops[b, i, s] = 0
            else:
                est[b, i, s, 0], est[b, i, s, 1] = old_est[j, 0], old_est[j, 1]
                drops[b, i, s] = od if held else od + 1
        x = state[b, i]
        zx, zy = _front(x[0], x[1], trig[i, 0], trig[i, 1], L)
        zd1, _, _ = _liss(t[b], ref[b, i, 0, 0], ref[b, i, 1, 0], ref[b, i, 2, 0],
                          ref[b, i, 3, 0])
        zd2, _, _ = _liss(t[b], ref[b, i, 0, 1], ref[b, i, 1, 1], ref[b, i, 2, 1],
                          ref[b, i, 3, 1])
        ex, ey = zx - zd1, zy - zd2
        track = np.sqrt(ex * ex + ey * ey)
        row = out_f[b, i]
        row[F_TRACK] = track
        cost, contact = out_b[b, i, B_COST], out_b[b, i, B_CONTACT]
        if rewards:
            r1, r2, r3, r4 = _rewards(track, row[F_U], row[F_U + 1], mu, cost, contact,
                                      weights[0], weights[1], weights[2], weights[3])
            row[F_REWARD], row[F_REWARD + 1], row[F_REWARD + 2], row[F_REWARD + 3] = (
                r1, r2, r3, r4)
            row[F_RSUM] = r1 + r2 + r3 + r4
        arena_out = abs(zx) > arena or abs(zy) > arena
        speed_out = (abs(x[3]) > vp[i, VP_VLIM]) or (abs(x[4]) > vp[i, VP_WLIM])
        out_b[b, i, B_ARENA], out_b[b, i, B_SPEED] = arena_out, speed_out
        out_b[b, i, B_TERM] = contact or arena_out or speed_out


@_stage
def _observe(b, state, t, ref, nb, est, sensed, oconsts, omoving, K, obs, taken, dist, trig):
    """Stage 5 of world ``b``: the observation rows (:mod:`.observations`)."""
    N, C = est.shape[1], est.shape[2]
    for i in range(N):
        x = state[b, i]
        L = oconsts[i, 4]
        c_, s_ = trig[i, 0], trig[i, 1]
        zx, zy = _front(x[0], x[1], c_, s_, L)
        row = obs[b, i]
        for ax in range(2):
            z_, v_, a_ = _liss(t[b], ref[b, i, 0, ax], ref[b, i, 1, ax], ref[b, i, 2, ax],
                               ref[b, i, 3, ax])
            row[O_ERR + ax] = (zx if ax == 0 else zy) - z_
            row[O_REF_V + ax] = v_
            row[O_REF_A + ax] = a_
        row[O_VEL], row[O_VEL + 1] = _fvel(c_, s_, x[3], x[4], L)
        row[O_COS], row[O_SIN] = c_, s_
        row[O_V], row[O_OMEGA] = x[3], x[4]
        for c in range(4):  # k, mu_bar, G, kappa
            row[O_K + c] = oconsts[i, c]
        for s in range(C):
            taken[s] = False
            if sensed[b, i, s]:
                rx, ry = est[b, i, s, 0] - zx, est[b, i, s, 1] - zy
                dist[s] = np.sqrt(rx * rx + ry * ry)
            else:
                dist[s] = np.inf
        for j in range(K):
            base = O_NB + 4 * j
            best = -1
            for s in range(C):  # the stable order: smallest distance, then slot (entity)
                if not taken[s] and sensed[b, i, s] and (best < 0 or dist[s] < dist[best]):
                    best = s
            if best < 0:
                row[base] = row[base + 1] = row[base + 2] = row[base + 3] = 0.0
                continue
            taken[best] = True
            row[base] = est[b, i, best, 0] - zx
            row[base + 1] = est[b, i, best, 1] - zy
            row[base + 2] = 1.0
            row[base + 3] = 1.0 if omoving[nb[b, i, best]] else 0.0


_CHUNKS = 32
"""Chunks of worlds per call of :func:`_run` (at most): enough to share out among the threads
(numba's scheduler balances them), few enough that the calls cost nothing beside the stages."""


@_inner
def _worlds(lo, hi, w, idx, first, last, p, st, ctl, k, fc, dr, out_f, out_b, oc, obs,
            scratch):
    """Stages ``first … last`` of the worlds ``idx[lo:hi]`` (world ``idx[q]`` uses row ``q`` of
    the draws; all of them row ``w`` of the scratch, the chunk's: its worlds run one after
    the other and a stage leaves nothing in the scratch for another, so the row stays in the
    cache however many worlds there are): the body of :func:`_run`, inlined into the serial
    kernel and called once per chunk of worlds by the parallel one (which so compiles a small
    loop around it, not a second copy of the stages inside its threads). ``k`` is
    :func:`.consts.unpack_consts` of the packed constants; returns ``(bad, over)``: the
    number of vehicles whose state is no longer finite and of worlds whose search overflowed
    the slots."""
    state, t, tick, key, ref, obst, mover, hist, nb, est, drops, sensed, nxt, over = st
    action, torque, on, background, any_on, ptr, rewards = ctl
    (vp, sens, lag_lo, lag_frac, max_drops, lag_group, lag_rep, gr, gR, gh, gK, diam, rule, dt,
     substeps, arena, weights, eta, moving, cooperative, covered, conflict, coop, assumed,
     reach, search) = k
    draws_u, draws_turn, draws_g, draws_drop, counter = dr
    oconsts, omoving, K = oc
    (rel_all, val_all, dist_all, slot_all, q_all, qm_all, taken_all, zf_all, shift_all,
     gate_all, cand_all, oid_all, oest_all, odr_all, cs_all, ci_all, cf_all, own_all,
     trig_all, _) = scratch
    bad = n_over = 0
    for q in range(lo, hi):
        b = idx[q]
        trig = trig_all[w]
        _headings(b, state, trig)  # (the actuation makes them again for the new state)
        if first <= 0 <= last:
            _command(b, state, t, ref, est, sensed, action, torque, background, vp, nb, moving,
                     gh, gR, covered, conflict, coop, assumed, eta, hist, ptr, on, any_on, rule,
                     out_f, out_b, own_all[w], trig)
        if first <= 1 <= last and any_on:
            _filter(b, nb, est, sensed, on, vp, gr, gR, gh, gK, rule, diam, eta, moving,
                    cooperative, fc, out_f, out_b, rel_all[w], val_all[w], slot_all[w],
                    q_all[w, 0], q_all[w, 1], q_all[w, 2], qm_all[w], q_all[w, 3])
        bad_b = 0
        if first <= 2 <= last:
            bad_b = _actuate(b, state, t, tick, obst, mover, hist, torque, on, any_on, vp, dt,
                             substeps, p, out_f, out_b, trig)
        bad += bad_b
        if bad_b:  # the world raises FloatingPointError: nothing is sensed from it
            continue
        if first <= 3 <= last:
            _search(b, state, hist, nxt, over, vp, sens, lag_lo, lag_frac, lag_group, lag_rep,
                    gr, diam, moving, reach, search, p, out_f, out_b, zf_all[w], shift_all[w],
                    gate_all[w], cand_all[w], cs_all[w], ci_all[w], cf_all[w], trig)
            if over[b] > 0:  # the world grows the slots and runs the rest again
                n_over += 1
                continue
        if first <= 4 <= last:
            _sense(q, b, state, t, tick, key, ref, hist, nb, est, drops, sensed, nxt, vp, sens,
                   lag_lo, lag_frac, max_drops, weights, arena, draws_u, draws_turn, draws_g,
                   draws_drop, counter, p, rewards, out_f, out_b, oid_all[w], oest_all[w],
                   odr_all[w], trig)
        if first <= 5 <= last:
            _observe(b, state, t, ref, nb, est, sensed, oconsts, omoving, K, obs, taken_all[w],
                     dist_all[w], trig)
    return bad, n_over


def work_arrays(n_worlds: int, N: int, C: int, E: int, G: int) -> tuple[np.ndarray, ...]:
    """The compiled stages' work arrays for calls of up to ``n_worlds`` worlds of N vehicles,
    C slots, E entities and G distinct delays (one row per chunk of worlds of :func:`_run`, at
    most :data:`_CHUNKS`; the worlds of a chunk run one after the other and share it): z_i − ẑ
    of one vehicle's slots, its values (17), the slots' constants, the CBF-QP's constraints and
    its solver's scratch, the observation's selection, the search's front points, shifts,
    radii, set and cell lists, the sense stage's copy of a vehicle's old slots, the command
    stage's own flags, the headings' cosines and sines, each chunk's counts. A world allocates
    them once (and again when its slots grow): a step allocates nothing inside the kernel (it
    is compiled without numba's runtime), so its memory is not handed back to the system and
    faulted in again at every step."""
    W, cells = max(min(int(n_worlds), _CHUNKS), 1), _grid_cells_max(E)
    return (np.empty((W, C, 2)), np.empty((W, C)), np.empty((W, C)), np.empty((W, 8, C)),
            np.empty((W, 4, C)), np.empty((W, C), dtype=np.bool_),
            np.empty((W, C), dtype=np.bool_), np.empty((W, N, 2)), np.empty((W, G)),
            np.empty((W, N)), np.empty((W, max(E, 1)), dtype=np.int64),
            np.empty((W, C), dtype=np.int64), np.empty((W, C, 2)),
            np.empty((W, C), dtype=np.int64), np.empty((W, cells + 1), dtype=np.int64),
            np.empty((W, max(E, 1)), dtype=np.int64), np.empty((W, cells), dtype=np.int64),
            np.empty((W, N), dtype=np.bool_), np.empty((W, N, 2)),
            np.empty((W, 2), dtype=np.int64))


def _run(first, last, idx, st, ctl, c, fc, dr, out_f, out_b, oc, obs, work):
    """Stages ``first … last`` (:data:`.consts.STAGES`) of the worlds ``idx``, world by world
    (:func:`_worlds`); returns ``(ptr, bad, over)``: the history's slot after the step, the
    number of vehicles whose state is no longer finite and the number of worlds whose search
    overflowed the slots (``st.over``; such a world skips the stages after the search). The
    arguments are those of :func:`.stages.run` (``work``: :func:`work_arrays`, at least
    ``min(len(idx), _CHUNKS)`` rows)."""
    hist, nb = st[7], st[8]
    ptr = ctl[5]
    H = hist.shape[1]
    p = (ptr + 1) % H if first <= 2 <= last else ptr
    N, E = nb.shape[1], hist.shape[2]
    k = _unpack(c, N, E)
    W = idx.shape[0]
    # Worlds are independent: _CHUNKS chunks, one call of _worlds each, shared out among
    # numba's threads when compiled parallel (inlined into the serial kernel).
    # Each chunk's counts go to its row of the last work array and are summed after the loop
    # (a parallel reduction would allocate: the kernel runs without numba's runtime).
    T = min(W, _CHUNKS)
    counts = work[-1]
    for j in numba.prange(T):
        counts[j, 0], counts[j, 1] = _worlds(np.int64(j * W // T), np.int64((j + 1) * W // T),
                                             j, idx, first, last, p, st, ctl, k, fc, dr, out_f,
                                             out_b, oc, obs, work)
    bad = n_over = 0
    for j in range(T):
        bad += counts[j, 0]
        n_over += counts[j, 1]
    return p, bad, n_over


def _filter_epilogue(u, u_nominal, mu_bar, on, active, given):
    """The compiled :func:`.stages.filter_epilogue` (the same arguments and results)."""
    B, N = u.shape[0], u.shape[1]
    out = np.empty((B, N, 2))
    act = np.empty((B, N), dtype=np.bool_)
    for b in range(B):
        for i in range(N):
            x, y = u[b, i, 0], u[b, i, 1]
            big = max(abs(x), abs(y))
            if big > 1e150:
                f = 1e150 / big
                x, y = x * f, y * f
            s = _scale(np.sqrt(x * x + y * y), mu_bar[i])
            x, y = x * s, y * s
            a = active[b, i] if given else (x != u_nominal[b, i, 0] or y != u_nominal[b, i, 1])
            a = a and on[b % on.shape[0], i]
            act[b, i] = a
            if a:
                out[b, i, 0], out[b, i, 1] = x, y
            else:
                out[b, i, 0], out[b, i, 1] = u_nominal[b, i, 0], u_nominal[b, i, 1]
    return out, act


_FILTER_EPILOGUE = _entry(_filter_epilogue)


def filter_epilogue(u: np.ndarray, u_nominal: np.ndarray, mu_bar: np.ndarray, on: np.ndarray,
                    active: np.ndarray, given: bool) -> tuple[np.ndarray, np.ndarray]:
    """The compiled :func:`.stages.filter_epilogue`, given its arrays as read-only C views
    (:func:`readonly_c`): one signature of the kernel whatever the caller's flags and layouts
    (each signature is a compile of its own)."""
    return _FILTER_EPILOGUE(readonly_c(u, np.float64), readonly_c(u_nominal, np.float64),
                            readonly_c(mu_bar, np.float64), readonly_c(on, np.bool_),
                            readonly_c(active, np.bool_), bool(given))


def readonly_c(a: np.ndarray, dtype: Any) -> np.ndarray:
    """A read-only C-contiguous view of ``a`` as ``dtype`` (no copy when it already is one):
    what a compiled kernel is given, so that its argument types, hence its specialisation
    (a compile of tens of seconds), do not depend on the caller's flags or layout."""
    v = np.ascontiguousarray(a, dtype=dtype).view()
    v.flags.writeable = False
    return v


PARALLEL_MIN_WORLDS = 64
"""From this many worlds on, :func:`run` runs on all cores (numba threads, each
running chunks of worlds); below, one thread (the thread start-up would dominate). Both run
the stages of :func:`_worlds` (the serial kernel has them inlined)."""

# The serial kernel has the world loop inlined (one compiled function: about 0.5 µs less per
# call, what a single env's step pays); the parallel one calls _worlds once per chunk, so it
# compiles a small loop around the stages, not a second copy of them inside numba's threads.
# (both without numba's runtime: the stages allocate nothing, see work_arrays)
_RUN_SERIAL = _entry(_run, calls=None if numba is None else {"_worlds": _stage(_worlds.py_func)},
                     nrt=False)
_RUN_PARALLEL = _entry(_run, parallel=True, nrt=False)

ENTRY_KERNELS = {"run": _RUN_SERIAL, "run_parallel": _RUN_PARALLEL,
                 "filter_epilogue": _FILTER_EPILOGUE}
"""Every kernel called from Python (numba dispatchers when numba is installed; their
``stats.cache_hits``/``cache_misses`` tell whether a process loaded or compiled them)."""

COMPILE_HOOKS: list[Callable[[str, bool], None]] = []
"""Called as ``hook(name, cacheable)`` just before this process compiles the stages kernel
``name`` (``"run"`` or ``"run_parallel"``): its first call finds it neither in memory nor in
numba's on-disk cache (:func:`cached`); ``cacheable``: numba has a cache to keep it in (else
every process compiles it). What a command's progress uses to say why the first step waits."""


def cached(name: str) -> bool:
    """Whether numba's on-disk cache holds the kernel ``name`` of :data:`ENTRY_KERNELS` for
    these sources (:data:`SOURCE_STAMP`), this machine (numba's target tuple) and this code, with
    its data file present: a process loads it instead of compiling. Reads the index only;
    False without numba or without a cache."""
    if name not in ENTRY_KERNELS:
        raise ValueError(f"name must be one of {sorted(ENTRY_KERNELS)}, got {name!r}")
    d = ENTRY_KERNELS[name]
    cache: Any = getattr(d, "_cache", None)
    index = _cache_index(d)
    if cache is None or index is None:
        return False
    try:
        codegen = d.targetctx.codegen()
        for key, data in index._load_index().items():
            if (key[1] == codegen.magic_tuple() and key[2] == cache._index_key(key[0], codegen)[2]
                    and os.path.exists(index._data_path(data))):
                return True
    except Exception:  # noqa: BLE001 - an unreadable index: numba compiles again too
        return False
    return False




class Runner:
    """The compiled stages of one world: numba's dispatcher at the first call, then the
    compiled function it chose for those argument types, called directly.

    A World builds every argument of a call itself with fixed dtypes, dimensions and layouts
    (its state and output arrays, the switches, the packed constants, draws as float64
    C arrays), so all its calls have the types of the first, and the dispatcher's look-up of
    ~30 arguments (about 2 µs a call) is done once. Where numba offers no such entry (another
    version), every call goes through the dispatcher."""

    __slots__ = ("dispatcher", "_entry", "call")

    def __init__(self, dispatcher: Any) -> None:  # a numba dispatcher
        self.dispatcher, self._entry = dispatcher, None
        # what the world's step calls: this runner until its first call has chosen the
        # compiled function, then that function itself (no Python frame between)
        self.call: Callable[..., Any] = self.__call__

    def __call__(self, *args: Any) -> Any:
        """The compiled stages on ``args`` (the arguments of :func:`.stages.run`)."""
        entry = self._entry
        if entry is not None:
            return entry(*args)
        if COMPILE_HOOKS and not self.dispatcher.signatures:  # this process's first call
            name = "run_parallel" if self.dispatcher is _RUN_PARALLEL else "run"
            if not cached(name):
                cacheable = _cache_index(self.dispatcher) is not None
                for hook in tuple(COMPILE_HOOKS):
                    hook(name, cacheable)
        res = self.dispatcher(*args)
        if numba is not None:
            sig = tuple(numba.typeof(a) for a in args)
            cres = self.dispatcher.overloads.get(sig)
            self._entry = getattr(cres, "entry_point", None)
            if self._entry is not None:
                self.call = self._entry
        return res

    def __reduce__(self) -> tuple[type[Runner], tuple[Any]]:
        # a copied world resolves its entry again
        return (Runner, (self.dispatcher,))


def run_for(n_worlds: int) -> Runner:
    """The compiled :func:`run` for a world of ``n_worlds`` worlds: serial below
    :data:`PARALLEL_MIN_WORLDS`, parallel from there (chosen once, when a world is built)."""
    return Runner(_RUN_PARALLEL if n_worlds >= PARALLEL_MIN_WORLDS else _RUN_SERIAL)

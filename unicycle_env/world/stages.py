"""The stages of one control period in numpy: the specification of the compiled stages.

:func:`run` has the signature of the compiled :func:`.kernels.run_for` kernels and the same
effect on the world's arrays and the step's columns (:mod:`.columns`): the stages ``first …
last`` of :data:`.consts.STAGES` for the worlds ``idx``, batched over worlds, vehicles and
entities. The math is the package's own batched functions (:mod:`unicycle_env.dynamics`,
:mod:`unicycle_env.actions`, :mod:`unicycle_env.sensing`, :mod:`unicycle_env.tracking`,
:mod:`unicycle_env.trajectories`, :mod:`unicycle_env.rewards`); the filter stage is the
filter's own ``filter`` (run by the world between two calls, :meth:`World.step
<unicycle_env.world.World.step>`), never part of :func:`run` here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from unicycle_env.safety.base import intervention_terms

from .. import dynamics as dyn
from ..actions import disc_scale, disc_to_square, square_to_disc
from ..rewards import reward_terms
from ..sensing import (
    clip_norm_terms,
    counter_uniform_terms,
    disc_noise_terms,
    normal_pair_terms,
    quantize_terms,
)
from ..tracking import tracking_law
from ..trajectories import lissajous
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
    StepConsts,
    unpack_consts,
)

if TYPE_CHECKING:
    from .consts import StepControl, StepDraws, StepState

__all__ = ["run", "filter_epilogue", "nominal_inputs", "nearest_estimates", "uncertified_periods",
           "delayed_centres",
           "grid_geometry", "Params"]


class Params:
    """The vehicle parameters of the packed table ``vp`` ``(N, 13)`` as attributes of ``(N,)``
    arrays (what the batched functions of :mod:`unicycle_env.dynamics` read)."""

    def __init__(self, vp: np.ndarray) -> None:
        self.rho, self.m, self.l, self.J = (vp[:, VP_RHO], vp[:, VP_M], vp[:, VP_L_AXLE],
                                            vp[:, VP_J])
        self.M, self.k, self.L, self.mu_bar = (vp[:, VP_TORQUE], vp[:, VP_K], vp[:, VP_L],
                                               vp[:, VP_MU])


def nominal_inputs(state: np.ndarray, action: np.ndarray, torque: np.ndarray,
                   p: Params) -> np.ndarray:
    """The linearised inputs u^o ``(W, N, 2)`` [m/s^2] that actions in ``[-1, 1]`` ask for:
    accelerations radially onto ‖u‖ <= mu_bar, torque actions (``torque`` ``(N,)`` True)
    ``a·M`` through the exact inverses of (2) and (5)."""
    u = p.mu_bar[:, None] * square_to_disc(action)
    if torque.any():
        f, tau = dyn.force_torque(state, action * p.M[:, None], p)
        u = np.where(torque[:, None], dyn.linearised_input(state, f, tau, p.L), u)
    return u


def nearest_estimates(z: np.ndarray, est: np.ndarray, sensed: np.ndarray) -> np.ndarray:
    """``(W, N)`` nearest estimated distance ‖z_i − ẑ_e‖ over the sensed slots [m] (inf when
    nothing is sensed); ``est`` ``(W, N, C, 2)``, ``sensed`` ``(W, N, C)``."""
    rel = z[:, :, None, :] - est
    d = np.sqrt(rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1])
    return np.where(sensed, d, np.inf).min(axis=-1, initial=np.inf)


def uncertified_periods(z: np.ndarray, est: np.ndarray, sensed: np.ndarray, nb: np.ndarray,
                        centres: np.ndarray, speed: np.ndarray, K: StepConsts,
                        on: np.ndarray) -> np.ndarray:
    """``(W, N)`` the periods outside what the vehicles' certificates cover
    (:mod:`unicycle_env.safety.neighbours`), from the estimates the law uses this period and
    the entities' true ``centres`` ``(W, E, 2)``: a sensed entity not covered (``K.covered``:
    its design uncertified, assuming smaller errors than the real ones, or the world's filter
    not the paper's law), a moving entity faster than the design assumes (a vehicle's true
    ``speed`` ``(W, N)`` |v|, a mover's bound ``K.eta``, against ``K.assumed``; a vehicle on
    wheel torques without a shield is bounded by nothing), anything sensed by a vehicle whose
    shield is off (``on``
    ``(W, N)``), condition (S) broken: some entity within its conflict radius r̄ (true
    distance) while more than one estimate lies within the rule's reach (h under
    ``most_urgent``, R under the other rules), or, for a cooperative design (Theorem 4.2), a
    vehicle within its conflict radius that is itself outside by the former three."""
    rel = z[:, :, None, :] - est
    d = np.sqrt(rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1])
    e = np.maximum(nb, 0)
    kind = K.moving[e].astype(np.int64)
    rows = np.arange(nb.shape[1])[None, :, None]
    reach = (K.gain_h if K.rule == RULE_MOST_URGENT else K.gain_R)[rows, kind]
    n_reach = (sensed & (d <= reach)).sum(axis=-1)
    true = z[:, :, None, :] - centres[np.arange(nb.shape[0])[:, None, None], e]
    near = sensed & (np.sqrt(true[..., 0] * true[..., 0] + true[..., 1] * true[..., 1])
                     <= K.conflict[rows, kind])
    N = nb.shape[1]
    fast = np.where(e < N, np.abs(speed[np.arange(nb.shape[0])[:, None, None],
                                        np.minimum(e, N - 1)]), K.eta[e])
    bare = (sensed & (~K.covered[rows, kind]
                      | ((kind == 1) & (fast > K.assumed[None, :, None] * (1.0 + 1e-9))))
            ).any(axis=-1)
    own = bare | (near.any(axis=-1) & (n_reach > 1)) | (sensed.any(axis=-1) & ~on)
    partner = near & (e < N) & own[np.arange(nb.shape[0])[:, None, None], np.minimum(e, N - 1)]
    return own | (K.coop[None, :] & ~own & partner.any(axis=-1))


def delayed_at(hist: np.ndarray, p: int, lag_lo: np.ndarray, lag_frac: np.ndarray,
               w: np.ndarray, i: np.ndarray | int, e: np.ndarray) -> np.ndarray:
    """``(..., 2)`` the centres of entities ``e`` at ``t − T_i`` as vehicles ``i`` measure
    them, by linear interpolation (24) in the history ``(W, H, E, 2)`` (rows ``w``) whose
    present slot is ``p``; ``w``, ``i``, ``e`` are broadcasting integer indices. The one numpy
    copy of the delayed centre (the compiled stages inline it per pair)."""
    H = hist.shape[1]
    i = np.asarray(i, dtype=np.int64)
    lo, hi = (p - lag_lo[i]) % H, (p - lag_lo[i] - 1) % H
    f = np.asarray(lag_frac[i])[..., None]
    return (1.0 - f) * hist[w, lo, e] + f * hist[w, hi, e]


def delayed_centres(hist: np.ndarray, p: int, lag_lo: np.ndarray,
                    lag_frac: np.ndarray) -> np.ndarray:
    """``(W, N, E, 2)`` entity centres at ``t − T_i`` (:func:`delayed_at` of every pair) in
    the history ``(W, H, E, 2)`` whose present slot is ``p``."""
    W, E, N = hist.shape[0], hist.shape[2], len(lag_lo)
    return delayed_at(hist, p, lag_lo, lag_frac, np.arange(W)[:, None, None],
                      np.arange(N)[None, :, None], np.arange(E)[None, None, :])


def _command(idx: np.ndarray, st: StepState, ctl: StepControl, K: StepConsts, p: Params,
             out_f: np.ndarray, out_b: np.ndarray) -> None:
    """Stage 0 (:func:`.kernels._command`)."""
    state, t, ref = st.state[idx], st.t[idx], st.ref[idx]
    action = np.clip(ctl.action[idx], -1.0, 1.0)
    z = dyn.front_point(state, p.L)
    if ctl.background.any():  # law (10) for the scripted vehicles, as acceleration actions
        vp = K.vp
        z_d, zd_d, zdd_d = lissajous(t[:, None], ref[:, :, 0], ref[:, :, 1], ref[:, :, 2],
                                     ref[:, :, 3])
        u = tracking_law(z, z_d, zd_d, zdd_d, vp[:, VP_K], vp[:, VP_G], kappa=vp[:, VP_KAPPA])
        law = np.clip(disc_to_square(u * np.asarray(disc_scale(np.sqrt(u[..., 0] * u[..., 0]
                                                                       + u[..., 1] * u[..., 1]),
                                                               p.mu_bar))[..., None]
                                     / p.mu_bar[:, None]), -1.0, 1.0)
        action = np.where(ctl.background[:, None], law, action)
    u_nom = nominal_inputs(state, action, ctl.torque, p)
    n = np.sqrt(u_nom[..., 0] * u_nom[..., 0] + u_nom[..., 1] * u_nom[..., 1])
    out_f[idx, :, F_ACT:F_ACT + 2] = action
    out_f[idx, :, F_UNOM:F_UNOM + 2] = u_nom
    out_f[idx, :, F_UFILT:F_UFILT + 2] = u_nom * np.asarray(disc_scale(n, p.mu_bar))[..., None]
    out_f[idx, :, F_Z:F_Z + 2] = z
    out_f[idx, :, F_ZDOT:F_ZDOT + 2] = dyn.front_velocity(state, p.L)
    est, sensed = st.est[idx], st.sensed[idx]
    out_f[idx, :, F_NEAR] = nearest_estimates(z, est, sensed)
    on = np.broadcast_to(ctl.on, (st.state.shape[0], state.shape[1]))[idx] & ctl.any_on
    out_b[idx, :, B_UNCERT] = uncertified_periods(z, est, sensed, st.nb[idx],
                                                  st.hist[idx, ctl.ptr], state[..., 3], K, on)
    out_f[idx, :, F_DIAG:] = 0.0
    out_b[idx, :, B_ACTIVE] = False


def _actuate(idx: np.ndarray, st: StepState, ctl: StepControl, K: StepConsts, p: Params,
             ptr: int, out_f: np.ndarray, out_b: np.ndarray) -> int:
    """Stage 2 (:func:`.kernels._actuate`)."""
    state = st.state[idx]
    a_cmd = out_f[idx, :, F_ACT:F_ACT + 2]
    u_nom = out_f[idx, :, F_UNOM:F_UNOM + 2]
    u_filt = out_f[idx, :, F_UFILT:F_UFILT + 2]
    on = np.broadcast_to(ctl.on, (st.state.shape[0], state.shape[1]))[idx] & ctl.any_on
    tq = ctl.torque
    active = out_b[idx, :, B_ACTIVE] & on
    if tq.any():  # a torque action beyond the disc is bounded even where the filter is idle
        n = np.sqrt(u_nom[..., 0] * u_nom[..., 0] + u_nom[..., 1] * u_nom[..., 1])
        active = active | (on & tq[None] & (disc_scale(n, p.mu_bar) < 1.0))
    mapped = disc_to_square(u_filt / p.mu_bar[:, None])
    asked = np.full(u_filt.shape, np.nan)
    if tq.any():
        force, tau = dyn.linearising_input(state, u_filt, p.L)
        torques = dyn.wheel_torques(state, force, tau, p)
        mapped = np.where(tq[:, None], torques / p.M[:, None], mapped)
        asked = np.where(active[..., None] & tq[:, None], torques, np.nan)
    action = np.where(active[..., None], np.clip(mapped, -1.0, 1.0), a_cmd)
    u = nominal_inputs(state, action, tq, p)
    force, tau = dyn.linearising_input(state, u, p.L)
    torques = dyn.wheel_torques(state, force, tau, p)
    if tq.any():
        torques = np.where(tq[:, None], action * p.M[:, None], torques)
    requested = np.where(np.isnan(asked), torques, asked)
    nxt, applied, _ = dyn.step_torque_hold(state, torques, p, K.dt, K.substeps)
    out_b[idx, :, B_ACTIVE] = active
    out_f[idx, :, F_ACT:F_ACT + 2] = action
    out_f[idx, :, F_U:F_U + 2] = u
    out_f[idx, :, F_INTERV] = intervention_terms(u[..., 0] - u_nom[..., 0],
                                                 u[..., 1] - u_nom[..., 1])
    out_f[idx, :, F_REQ:F_REQ + 2] = requested
    out_f[idx, :, F_TQ:F_TQ + 2] = applied
    out_b[idx, :, B_SAT] = np.any(np.abs(requested) > p.M[:, None], axis=-1)
    st.state[idx] = nxt
    st.t[idx] = st.t[idx] + K.dt
    st.tick[idx] = st.tick[idx] + 1
    t = st.t[idx]
    parts = [nxt[..., :2], st.obst[idx]]
    if st.mover.shape[1]:
        mv = st.mover[idx]
        parts.append(lissajous(t[:, None], mv[:, :, 0], mv[:, :, 1], mv[:, :, 2],
                               mv[:, :, 3])[0])
    st.hist[idx, ptr] = np.concatenate(parts, axis=1)
    return int((~np.isfinite(nxt).all(axis=-1)).sum())


def grid_geometry(z: np.ndarray, radius: np.ndarray, E: int,
                  grid: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The search grid of each world: ``(origin (W, 2), cell (W,), dims (W, 2), eps (W,))``
    over the bounding box of the front points ``(W, N, 2)`` (entities outside it go to its
    edge cells, which keeps every ring bound: they are farther still, so a far obstacle does
    not coarsen the grid): cell side the larger of the largest search ``radius`` ``(W,)`` [m]
    and the side that keeps at most :data:`GRID_CELLS_PER_ENTITY`·E cells; one cell when
    ``grid`` is False (the all-pairs search) or the box is not finite. ``eps`` [m] bounds the
    rounding of a cell assignment (what the ring bounds give away)."""
    lo, hi = z.min(axis=1), z.max(axis=1)
    ext = (hi - lo).max(axis=-1)
    eps = 1e-9 * (1.0 + ext + np.abs(lo).max(axis=-1) + np.abs(hi).max(axis=-1))
    side = np.ceil(np.sqrt(GRID_CELLS_PER_ENTITY * max(E, 1)))
    with np.errstate(invalid="ignore", over="ignore"):
        cell = np.maximum(np.maximum(radius, ext / side), 1e-9)
        fine = np.isfinite(ext) & np.isfinite(cell) & grid
        n = np.floor((hi - lo) / np.where(fine, cell, 1.0)[:, None]) + 1
    dims = np.where(fine[:, None], n, 1).astype(np.int64)
    return lo, cell, dims, eps


def _cells(pos: np.ndarray, lo: np.ndarray, cell: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """``(..., 2)`` int64 cell coordinates of points ``pos`` ``(W, K, 2)`` (clipped into the
    grid: a rounding at the box's edge)."""
    with np.errstate(invalid="ignore", over="ignore"):
        c = np.floor((pos - lo[:, None]) / cell[:, None, None])
    c = np.clip(np.nan_to_num(c, nan=0.0), 0, dims[:, None] - 1)  # (outside: the edge cells)
    return c.astype(np.int64)


def _search(idx: np.ndarray, st: StepState, K: StepConsts, p: Params, ptr: int,
            out_f: np.ndarray, out_b: np.ndarray) -> None:
    """Stage 3 (:func:`.kernels._search`): the new sensed sets into ``st.next`` and the
    true-distance measurements, by rings of grid cells around each front point until every
    entity that can matter was seen.

    Per vehicle i: entity e (not itself) is sensed iff ``‖z_i − z_e^c(t − T_i)‖ <= R_i``
    (the delayed centre, interpolated in the history); the present centres are within
    ``D_i = max_e ‖z_e^c(t) − z_e^c(t − T_i)‖`` of the delayed ones, so the rings reach
    ``R_i + D_i`` of the present centres, the contact reach ``L_i + (d_i + max d_e)/2``, and
    far enough to settle the nearest entity (``min_distance``) and the smallest margin
    ``‖z_i − z_e^c‖ − r_ie`` exactly. A set larger than the slots (C) is not written: the
    world's ``over`` holds its size and the world grows the slots and searches again."""
    W, N, C = len(idx), st.nb.shape[1], st.nb.shape[2]
    E = st.hist.shape[2]
    x = st.state[idx]
    z = dyn.front_point(x, p.L)
    hist = st.hist[idx]
    cen = hist[:, ptr]  # (W, E, 2) the present centres
    R = K.sens[:, 5]
    kind = K.moving.astype(np.int64)
    gr_e = K.gain_r[:, kind]  # (N, E)
    rmax = K.gain_r.max(axis=1)
    # D_i: how far the delayed centres a vehicle measures lie from the present ones
    shift = np.zeros((W, N))
    for g, j in enumerate(K.lag_rep.tolist()):
        m = delayed_at(hist, ptr, K.lag_lo, K.lag_frac, np.arange(W)[:, None], j,
                       np.arange(E)[None])
        dx, dy = cen[..., 0] - m[..., 0], cen[..., 1] - m[..., 1]
        shift[:, K.lag_group == g] = np.sqrt(dx * dx + dy * dy).max(axis=1, initial=0.0)[:, None]
    gate = R[None] + shift
    gate = gate + 1e-9 * (1.0 + gate + np.abs(z).max(axis=-1))
    reach = np.maximum(gate, K.reach[None])  # (W, N) every pair within must be seen
    lo, cell, dims, eps = grid_geometry(z, reach.max(axis=1), E, bool(K.search))
    ce = _cells(cen, lo, cell, dims)  # (W, E, 2)
    ncell = dims[:, 0] * dims[:, 1]
    base = np.concatenate([[0], np.cumsum(ncell)[:-1]])
    gid = (base[:, None] + ce[..., 0] * dims[:, 1:2] + ce[..., 1]).ravel()
    order = np.argsort(gid, kind="stable")  # entities by cell, then index
    sorted_gid = gid[order]
    ent = order % E
    zc = _cells(z, lo, cell, dims)  # (W, N, 2)
    Q = W * N
    qw = np.repeat(np.arange(W), N)
    qi = np.tile(np.arange(N), W)
    zq, xq = z.reshape(Q, 2), x.reshape(Q, 5)
    dmin = np.full(Q, np.inf)
    margin = np.full(Q, np.inf)
    cost = np.zeros(Q, dtype=bool)
    contact = np.zeros(Q, dtype=bool)
    gates_q, gates_e = [], []
    active = np.arange(Q)
    k = 0
    while active.size:
        if k == 0:
            off = np.zeros((1, 2), dtype=np.int64)
        else:
            r_ = np.arange(-k, k + 1)
            off = np.array([(a, b) for a in r_ for b in r_ if max(abs(a), abs(b)) == k],
                           dtype=np.int64)
        aw = qw[active]
        cx = zc.reshape(Q, 2)[active, None, 0] + off[None, :, 0]
        cy = zc.reshape(Q, 2)[active, None, 1] + off[None, :, 1]
        ok = (cx >= 0) & (cy >= 0) & (cx < dims[aw, None, 0]) & (cy < dims[aw, None, 1])
        g = base[aw, None] + cx * dims[aw, None, 1] + cy
        start = np.searchsorted(sorted_gid, g, side="left")
        count = np.where(ok, np.searchsorted(sorted_gid, g, side="right") - start, 0)
        n = count.ravel()
        rows = np.repeat(np.repeat(active, len(off)), n)
        first = np.repeat(start.ravel(), n)
        within = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        pos = first + within
        e = ent[pos]
        i = qi[rows]
        keep = e != i  # never itself (vehicles are the entities 0 … N−1)
        rows, e, i = rows[keep], e[keep], i[keep]
        w = qw[rows]
        ox, oy = zq[rows, 0] - cen[w, e, 0], zq[rows, 1] - cen[w, e, 1]
        dist = np.sqrt(ox * ox + oy * oy)
        np.minimum.at(dmin, rows, dist)
        r_ie = gr_e[i, e]
        np.minimum.at(margin, rows, dist - r_ie)
        cost[rows[dist < r_ie]] = True
        bx, by = xq[rows, 0] - cen[w, e, 0], xq[rows, 1] - cen[w, e, 1]
        touch = np.sqrt(bx * bx + by * by) < 0.5 * (K.vp[i, VP_D] + K.diam[e])
        contact[rows[touch]] = True
        m = delayed_at(hist, ptr, K.lag_lo, K.lag_frac, w, i, e)
        sx, sy = zq[rows, 0] - m[:, 0], zq[rows, 1] - m[:, 1]
        inside = np.sqrt(sx * sx + sy * sy) <= R[i]
        gates_q.append(rows[inside])
        gates_e.append(e[inside])
        # Entities beyond ring k lie at least k·cell from z (less the rounding eps).
        lb = k * cell[qw[active]] - eps[qw[active]]
        need = np.maximum(np.maximum(reach.ravel()[active], dmin[active]),
                          margin[active] + rmax[qi[active]])
        done = (lb >= need) | (k >= dims[qw[active]].max(axis=-1))
        active = active[~done]
        k += 1
    gq = np.concatenate(gates_q) if gates_q else np.zeros(0, np.int64)
    ge = np.concatenate(gates_e) if gates_e else np.zeros(0, np.int64)
    o = np.argsort(gq * E + ge, kind="stable")
    gq, ge = gq[o], ge[o]
    n_q = np.bincount(gq, minlength=Q)
    slot = np.arange(gq.size) - np.repeat(np.cumsum(n_q) - n_q, n_q)
    big = n_q.reshape(W, N).max(axis=1, initial=0)
    st.over[idx] = np.where(big > C, big, 0)
    fits = n_q[gq] <= C
    nxt = np.full((W, N, C), -1, dtype=np.int64)
    nxt[qw[gq[fits]], qi[gq[fits]], slot[fits]] = ge[fits]
    st.next[idx] = np.where((n_q.reshape(W, N) > C)[..., None], st.next[idx], nxt)
    out_f[idx, :, F_DMIN] = dmin.reshape(W, N)
    out_f[idx, :, F_MARGIN] = margin.reshape(W, N)
    out_b[idx, :, B_COST] = cost.reshape(W, N)
    out_b[idx, :, B_CONTACT] = contact.reshape(W, N)


def _sense(idx: np.ndarray, st: StepState, ctl: StepControl, K: StepConsts, p: Params, ptr: int,
           dr: StepDraws, out_f: np.ndarray, out_b: np.ndarray) -> None:
    """Stage 4 (:func:`.kernels._sense`): the estimates of the new sets (``st.next``), merged
    with the held tracks (``st.nb``), then the tracking error, rewards and termination."""
    W, N, C = len(idx), st.nb.shape[1], st.nb.shape[2]
    E = st.hist.shape[2]
    state = st.state[idx]
    z = dyn.front_point(state, p.L)
    hist = st.hist[idx]
    sens = K.sens
    radius, std, clip, quant, dropout = sens[:, 0], sens[:, 1], sens[:, 2], sens[:, 3], sens[:, 4]
    nxt, old = st.next[idx], st.nb[idx]
    sensed = nxt >= 0
    # The held track of each new slot's entity (both rows in increasing entity order).
    rowid = np.arange(W * N).reshape(W, N, 1) * (E + 1)
    old_key = np.where(old >= 0, rowid + old, rowid + E).ravel()
    new_key = np.where(sensed, rowid + nxt, rowid + E).ravel()
    at = np.minimum(np.searchsorted(old_key, new_key), old_key.size - 1)
    had = (old_key[at] == new_key).reshape(W, N, C) & sensed
    old_est = st.est[idx].reshape(-1, 2)[at].reshape(W, N, C, 2)
    old_drops = st.drops[idx].ravel()[at].reshape(W, N, C)
    e = np.maximum(nxt, 0)
    ii = np.arange(N)[None, :, None]
    wi = np.arange(W)[:, None, None]
    meas = delayed_at(hist, ptr, K.lag_lo, K.lag_frac, wi, ii, e)
    if dr.counter:
        key = st.key[idx][:, None, None]
        tick = np.broadcast_to(st.tick[idx][:, None, None], e.shape)

        def draw(ch: int) -> np.ndarray:
            return np.asarray(counter_uniform_terms(key, tick, ii, e, ch))

        u, turn = (draw(0), draw(1)) if np.any(radius > 0) else (None, None)
        gauss = (np.stack(normal_pair_terms(draw(2), draw(3)), axis=-1) if np.any(std > 0)
                 else None)
        drop = draw(4) if np.any(dropout > 0) else None
    else:
        u, turn = (dr.u, dr.turn) if dr.u.size else (None, None)
        gauss = dr.gauss if dr.gauss.size else None
        drop = dr.drop if dr.drop.size else None
    if u is not None and turn is not None:
        nx, ny = disc_noise_terms(radius[None, :, None], u, turn)
        meas = meas + np.stack([nx, ny], axis=-1)
    if gauss is not None:
        s = std[None, :, None]
        gx, gy = clip_norm_terms(gauss[..., 0] * s, gauss[..., 1] * s, clip[None, :, None] * s)
        meas = meas + np.stack([gx, gy], axis=-1)
    meas = np.asarray(quantize_terms(meas, quant[None, :, None, None]))
    fresh = np.ones(sensed.shape, dtype=bool)
    if drop is not None:
        lost = drop < dropout[None, :, None]
        forced = old_drops >= K.max_drops[None, :, None]
        fresh = ~lost | forced | ~had
    # Between samples (every sample_steps periods) a held track keeps its estimate and its
    # count of lost samples.
    between = (st.tick[idx][:, None] % sens[:, 6].astype(np.int64)[None, :] != 0)[..., None] & had
    fresh &= ~between
    # Only entities in range are measured; out of range a track is dropped, so the first
    # sample after entering range is always received.
    st.est[idx] = np.where((fresh & sensed)[..., None], meas,
                           np.where(sensed[..., None], old_est, 0.0))
    st.drops[idx] = np.where(sensed & ~fresh, np.where(between, old_drops, old_drops + 1), 0)
    st.nb[idx] = nxt
    st.sensed[idx] = sensed
    t = st.t[idx]
    ref = st.ref[idx]
    z_d = lissajous(t[:, None], ref[:, :, 0], ref[:, :, 1], ref[:, :, 2], ref[:, :, 3])[0]
    dz = z - z_d
    track = np.sqrt(dz[..., 0] * dz[..., 0] + dz[..., 1] * dz[..., 1])
    cost, contact = out_b[idx, :, B_COST], out_b[idx, :, B_CONTACT]
    out_f[idx, :, F_TRACK] = track
    arena_out = np.any(np.abs(z) > K.arena, axis=-1)
    speed_out = ((np.abs(state[..., 3]) > K.vp[:, VP_VLIM])
                 | (np.abs(state[..., 4]) > K.vp[:, VP_WLIM]))
    out_b[idx, :, B_ARENA], out_b[idx, :, B_SPEED] = arena_out, speed_out
    out_b[idx, :, B_TERM] = contact | arena_out | speed_out
    if ctl.rewards:
        u_ = out_f[idx, :, F_U:F_U + 2]
        w = K.weights
        terms = reward_terms(track, u_[..., 0], u_[..., 1], p.mu_bar, cost, contact, w[0], w[1],
                             w[2], w[3])
        for j, term in enumerate(terms):
            out_f[idx, :, F_REWARD + j] = term
        out_f[idx, :, F_RSUM] = terms[0] + terms[1] + terms[2] + terms[3]


def _observe(idx: np.ndarray, st: StepState, oc: tuple, obs: np.ndarray) -> None:
    """Stage 5 (:func:`.kernels._observe`): the rows of
    :class:`~unicycle_env.world.observations.ObservationLayout`."""
    oconsts, omoving, n_nb = oc
    x = st.state[idx]
    t, ref = st.t[idx], st.ref[idx]
    L = oconsts[:, 4]
    z = dyn.front_point(x, L)
    z_d, zd_d, zdd_d = lissajous(t[:, None], ref[:, :, 0], ref[:, :, 1], ref[:, :, 2],
                                 ref[:, :, 3])
    W, N = x.shape[:2]
    const = np.broadcast_to(oconsts[:, :4], (W, N, 4))
    parts = [z - z_d, zd_d, zdd_d, dyn.front_velocity(x, L), np.cos(x[..., 2:3]),
             np.sin(x[..., 2:3]), x[..., 3:5], const]
    if n_nb:
        est, sensed, nb = st.est[idx], st.sensed[idx], st.nb[idx]
        rel = est - z[:, :, None, :]
        dist = np.where(sensed, np.sqrt(rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1]),
                        np.inf)
        order = np.argsort(dist, axis=-1, kind="stable")[..., :n_nb]  # ties: entity order
        sel_rel = np.take_along_axis(rel, order[..., None], axis=-2)
        present = np.take_along_axis(sensed, order, axis=-1)
        moving = omoving[np.maximum(np.take_along_axis(nb, order, axis=-1), 0)] & present
        sel_rel = np.where(present[..., None], sel_rel, 0.0)
        nb = np.concatenate([sel_rel, present[..., None], moving[..., None]], axis=-1)
        if nb.shape[2] < n_nb:
            nb = np.concatenate([nb, np.zeros((W, N, n_nb - nb.shape[2], 4))], axis=2)
        parts.append(nb.reshape(W, N, 4 * n_nb))
    obs[idx] = np.concatenate(parts, axis=-1).astype(np.float32)


def filter_epilogue(u: np.ndarray, u_nominal: np.ndarray, mu_bar: np.ndarray, on: np.ndarray,
                    active: np.ndarray, given: bool) -> tuple[np.ndarray, np.ndarray]:
    """What the world enforces around a Python filter's result (after the checks of
    :meth:`World.filter_outputs <unicycle_env.world.World.filter_outputs>`): u ``(B, N, 2)``
    (finite) with a vector beyond 1e150 scaled to it, projected onto ‖u‖ <= mu_bar ``(N,)``;
    the flags ``active`` ``(B, N)`` if ``given``, else where u differs from ``u_nominal``,
    and only where ``on`` (``(1, N)`` or ``(B, N)``); ``u_nominal`` bit for bit where not
    active. Returns ``(u, active)``; compiled: :func:`.kernels.filter_epilogue`."""
    big = np.abs(u).max(axis=-1, keepdims=True)
    huge = big > 1e150
    u = np.where(huge, u * (1e150 / np.where(huge, big, 1.0)), u)  # a finite norm
    n = np.sqrt(u[..., 0] * u[..., 0] + u[..., 1] * u[..., 1])
    u = u * np.asarray(disc_scale(n, mu_bar))[..., None]
    act = active if given else np.any(u != u_nominal, axis=-1)
    act = act & on
    return np.where(act[..., None], u, u_nominal), act


def run(first: int, last: int, idx: np.ndarray, st: tuple, ctl: tuple, c: tuple, fc: tuple,
        dr: tuple, out_f: np.ndarray, out_b: np.ndarray, oc: tuple, obs: np.ndarray,
        work: tuple) -> tuple[int, int, int]:
    """Stages ``first … last`` of :data:`.consts.STAGES` for the worlds ``idx`` (int64
    indices), in numpy; returns ``(ptr, bad, over)``: the history's slot after the step, the
    number of vehicles whose state is no longer finite and the number of worlds whose search
    found a set larger than the slots (``st.over``: such a world skips the stages after the
    search; the world grows the slots and runs them again).

    Args:
        st: the world's :class:`~.consts.StepState` (a tuple in its field order), updated in
            place; ctl: the :class:`~.consts.StepControl`; c: the packed constants
            (:func:`~.consts.pack_consts`); fc: the built-in filter's options (unused: in numpy
            stage 1 is the filter's own ``filter``, which the world runs between two calls,
            and nothing here); dr: the :class:`~.consts.StepDraws` of the sensing update (one
            row per world of ``idx``, or ``counter``); out_f, out_b: the step's columns
            (:mod:`.columns`), written for the worlds ``idx``; oc: the observation's constants
            ``(consts (N, 5), moving (E,), K)``; obs: ``(B, N, D)`` float32 observations,
            written by the observe stage; work: the compiled stages' work arrays
            (:func:`.kernels.work_arrays`, which the world holds), unused here.
    """
    from .consts import (
        S_ACTUATE,
        S_COMMAND,
        S_OBSERVE,
        S_SEARCH,
        S_SENSE,
        StepControl,
        StepDraws,
        StepState,
    )

    st, ctl, dr = StepState(*st), StepControl(*ctl), StepDraws(*dr)
    N, E = st.nb.shape[1], st.hist.shape[2]
    K = StepConsts(*unpack_consts(c, N, E))
    p = Params(K.vp)
    ptr = (ctl.ptr + 1) % st.hist.shape[1] if first <= S_ACTUATE <= last else ctl.ptr
    bad = n_over = 0
    if first <= S_COMMAND <= last:
        _command(idx, st, ctl, K, p, out_f, out_b)
    if first <= S_ACTUATE <= last:
        with np.errstate(invalid="ignore", over="ignore"):  # a non-finite state is counted
            bad = _actuate(idx, st, ctl, K, p, ptr, out_f, out_b)
        if bad:  # the world raises FloatingPointError: nothing is sensed from it
            return ptr, bad, n_over
    if first <= S_SEARCH <= last:
        with np.errstate(over="ignore", invalid="ignore"):  # far centres: infinite distances
            _search(idx, st, K, p, ptr, out_f, out_b)
        rest = st.over[idx] == 0
        n_over = int(rest.size - np.count_nonzero(rest))
        if last > S_SEARCH:
            if n_over:
                if dr.u.size or dr.gauss.size or dr.drop.size:  # the draws' rows follow idx
                    u, turn, gauss, drop = (a[rest] if a.size else a for a in dr[:4])
                    dr = StepDraws(u, turn, gauss, drop, dr.counter)
                idx = idx[rest]
    if first <= S_SENSE <= last:
        with np.errstate(over="ignore", invalid="ignore"):
            _sense(idx, st, ctl, K, p, ptr, dr, out_f, out_b)
    if first <= S_OBSERVE <= last:
        _observe(idx, st, oc, obs)
    return ptr, bad, n_over

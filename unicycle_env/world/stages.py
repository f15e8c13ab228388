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
from ..sensing import clip_norm_terms, disc_noise_terms, quantize_terms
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

__all__ = ["run", "filter_epilogue", "nominal_inputs", "nearest_estimates", "delayed_centres",
           "Params"]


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
    """``(W, N)`` nearest estimated distance ‖z_i − ẑ_e‖ over sensed entities [m] (inf when
    nothing is sensed)."""
    rel = np.linalg.norm(z[:, :, None, :] - est, axis=-1)
    return np.where(sensed, rel, np.inf).min(axis=-1, initial=np.inf)


def delayed_centres(hist: np.ndarray, p: int, lag_lo: np.ndarray,
                    lag_frac: np.ndarray) -> np.ndarray:
    """``(W, N, E, 2)`` entity centres at ``t − T_i`` by linear interpolation (24) in the
    history ``(W, H, E, 2)`` whose present slot is ``p``."""
    H = hist.shape[1]
    lo = (p - lag_lo) % H
    hi = (p - lag_lo - 1) % H
    f = lag_frac[None, :, None, None]
    return (1.0 - f) * hist[:, lo] + f * hist[:, hi]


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
    out_f[idx, :, F_NEAR] = nearest_estimates(z, st.est[idx], st.sensed[idx])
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
    t = st.t[idx]
    parts = [nxt[..., :2], st.obst[idx]]
    if st.mover.shape[1]:
        mv = st.mover[idx]
        parts.append(lissajous(t[:, None], mv[:, :, 0], mv[:, :, 1], mv[:, :, 2],
                               mv[:, :, 3])[0])
    st.hist[idx, ptr] = np.concatenate(parts, axis=1)
    return int((~np.isfinite(nxt).all(axis=-1)).sum())


def _sense(idx: np.ndarray, st: StepState, ctl: StepControl, K: StepConsts, p: Params, ptr: int,
           dr: StepDraws, out_f: np.ndarray, out_b: np.ndarray) -> None:
    """Stage 3 (:func:`.kernels._sense`)."""
    state = st.state[idx]
    z = dyn.front_point(state, p.L)
    hist = st.hist[idx]
    meas = delayed_centres(hist, ptr, K.lag_lo, K.lag_frac)
    sens = K.sens
    R, radius, std, clip, quant, dropout = (sens[:, 5], sens[:, 0], sens[:, 1], sens[:, 2],
                                            sens[:, 3], sens[:, 4])
    # The gate: the delayed noise-free centre z_e^c(t − T_i) within R_i of z_i(t), the
    # position the measurement reports (the world's module docstring, "Sensing").
    dist = np.linalg.norm(z[:, :, None, :] - meas, axis=-1)
    sensed = (dist <= R[None, :, None]) & K.not_self[None]
    if dr.u.size:
        nx, ny = disc_noise_terms(radius[None, :, None], dr.u, dr.turn)
        meas = meas + np.stack([nx, ny], axis=-1)
    if dr.gauss.size:
        s = std[None, :, None]
        gx, gy = clip_norm_terms(dr.gauss[..., 0] * s, dr.gauss[..., 1] * s,
                                 clip[None, :, None] * s)
        meas = meas + np.stack([gx, gy], axis=-1)
    meas = np.asarray(quantize_terms(meas, quant[None, :, None, None]))
    has_est, drops = st.has_est[idx], st.drops[idx]
    fresh = np.ones(meas.shape[:-1], dtype=bool)
    if dr.drop.size:
        lost = dr.drop < dropout[None, :, None]
        forced = drops >= K.max_drops[None, :, None]
        fresh = ~lost | forced | ~has_est
    # Only entities in range are measured; out of range a track is dropped, so the first
    # sample after entering range is always received.
    st.est[idx] = np.where((fresh & sensed)[..., None], meas, st.est[idx])
    st.drops[idx] = np.where(sensed & ~fresh, drops + 1, 0)
    st.has_est[idx] = sensed
    st.sensed[idx] = sensed
    # The measurements, at the present centres (true positions, for metrics only).
    centres = hist[:, ptr]
    off = np.linalg.norm(z[:, :, None, :] - centres[:, None], axis=-1)
    dist = np.where(K.not_self[None], off, np.inf)
    t = st.t[idx]
    ref = st.ref[idx]
    z_d = lissajous(t[:, None], ref[:, :, 0], ref[:, :, 1], ref[:, :, 2], ref[:, :, 3])[0]
    track = np.linalg.norm(z - z_d, axis=-1)
    cdist = np.linalg.norm(state[:, :, None, :2] - centres[:, None], axis=-1)
    touch = cdist < 0.5 * (K.vp[:, VP_D][:, None] + K.diam[None, :])
    contact = np.any(touch & K.not_self[None], axis=-1)
    cost = np.any(dist < K.gain_r[None], axis=-1)
    out_f[idx, :, F_DMIN] = dist.min(axis=-1, initial=np.inf)
    out_f[idx, :, F_MARGIN] = (dist - K.gain_r[None]).min(axis=-1, initial=np.inf)
    out_f[idx, :, F_TRACK] = track
    out_b[idx, :, B_COST] = cost
    out_b[idx, :, B_CONTACT] = contact
    arena_out = np.any(np.abs(z) > K.arena, axis=-1)
    speed_out = ((np.abs(state[..., 3]) > K.vp[:, VP_VLIM])
                 | (np.abs(state[..., 4]) > K.vp[:, VP_WLIM]))
    out_b[idx, :, B_ARENA], out_b[idx, :, B_SPEED] = arena_out, speed_out
    out_b[idx, :, B_TERM] = contact | arena_out | speed_out
    if ctl.rewards:
        u = out_f[idx, :, F_U:F_U + 2]
        w = K.weights
        terms = reward_terms(track, u[..., 0], u[..., 1], p.mu_bar, cost, contact, w[0], w[1],
                             w[2], w[3])
        for j, term in enumerate(terms):
            out_f[idx, :, F_REWARD + j] = term
        out_f[idx, :, F_RSUM] = terms[0] + terms[1] + terms[2] + terms[3]


def _observe(idx: np.ndarray, st: StepState, oc: tuple, obs: np.ndarray) -> None:
    """Stage 4 (:func:`.kernels._observe`): the rows of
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
        est, sensed = st.est[idx], st.sensed[idx]
        rel = est - z[:, :, None, :]
        dist = np.where(sensed, np.linalg.norm(rel, axis=-1), np.inf)
        order = np.argsort(dist, axis=-1, kind="stable")[..., :n_nb]
        sel_rel = np.take_along_axis(rel, order[..., None], axis=-2)
        present = np.take_along_axis(sensed, order, axis=-1)
        moving = omoving[order] & present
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
        dr: tuple, out_f: np.ndarray, out_b: np.ndarray, oc: tuple,
        obs: np.ndarray) -> tuple[int, int]:
    """Stages ``first … last`` of :data:`.consts.STAGES` for the worlds ``idx`` (int64
    indices), in numpy; returns ``(ptr, bad)``: the history's slot after the step and the
    number of vehicles whose state is no longer finite.

    Args:
        st: the world's :class:`~.consts.StepState` (a tuple in its field order), updated in
            place; ctl: the :class:`~.consts.StepControl`; c: the packed constants
            (:func:`~.consts.pack_consts`); fc: the built-in filter's options (unused: in numpy
            stage 1 is the filter's own ``filter``, which the world runs between two calls,
            and nothing here); dr: the
            :class:`~.consts.StepDraws` of the sensing update, one row per world of ``idx``;
            out_f, out_b: the step's columns (:mod:`.columns`), written for the worlds
            ``idx``; oc: the observation's constants ``(consts (N, 5), moving (E,), K)``; obs:
            ``(B, N, D)`` float32 observations, written by stage 4.
    """
    from .consts import StepControl, StepDraws, StepState

    st, ctl, dr = StepState(*st), StepControl(*ctl), StepDraws(*dr)
    N, E = st.est.shape[1], st.est.shape[2]
    K = StepConsts(*unpack_consts(c, N, E))
    p = Params(K.vp)
    ptr = (ctl.ptr + 1) % st.hist.shape[1] if first <= 2 <= last else ctl.ptr
    bad = 0
    if first <= 0 <= last:
        _command(idx, st, ctl, K, p, out_f, out_b)
    if first <= 2 <= last:
        with np.errstate(invalid="ignore", over="ignore"):  # a non-finite state is counted
            bad = _actuate(idx, st, ctl, K, p, ptr, out_f, out_b)
        if bad:  # the world raises FloatingPointError: nothing is sensed from it
            return ptr, bad
    if first <= 3 <= last:
        _sense(idx, st, ctl, K, p, ptr, dr, out_f, out_b)
    if first <= 4 <= last:
        _observe(idx, st, oc, obs)
    return ptr, bad

"""Optional compiled kernels (numba), each built from the package's own elementwise math.

Used when numba is importable and the environment variable ``UNICYCLE_BACKEND`` is not
``numpy``; otherwise the pure numpy path runs. The kernels call the same functions as the
numpy path (:func:`unicycle_env.dynamics.rhs_terms`), compiled for scalars, so no equation is
written twice; tests check both paths agree to 1e-12.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["enabled", "rk4_torque_hold", "shield_inputs"]

try:  # pragma: no cover - depends on the installation
    import numba
except ImportError:  # pragma: no cover
    numba = None

_KERNELS: dict = {}


def enabled() -> bool:
    """Whether the compiled kernels are in use."""
    return numba is not None and os.environ.get("UNICYCLE_BACKEND", "").lower() != "numpy"


def _build_rk4():
    from .dynamics import rhs_terms

    f = numba.njit(cache=True, fastmath=False)(rhs_terms)

    @numba.njit(cache=True, fastmath=False)
    def kernel(x, t, rho, m, l, J, dt, substeps):
        out = np.empty_like(x)
        h = dt / substeps
        P = rho.shape[0]
        for n in range(x.shape[0]):
            j = n % P
            s0, s1, s2, s3, s4 = x[n, 0], x[n, 1], x[n, 2], x[n, 3], x[n, 4]
            a, b, c, d, e, g = t[n, 0], t[n, 1], rho[j], m[j], l[j], J[j]
            for _ in range(substeps):
                k1 = f(s2, s3, s4, a, b, c, d, e, g)
                k2 = f(s2 + 0.5 * h * k1[2], s3 + 0.5 * h * k1[3], s4 + 0.5 * h * k1[4],
                       a, b, c, d, e, g)
                k3 = f(s2 + 0.5 * h * k2[2], s3 + 0.5 * h * k2[3], s4 + 0.5 * h * k2[4],
                       a, b, c, d, e, g)
                k4 = f(s2 + h * k3[2], s3 + h * k3[3], s4 + h * k3[4], a, b, c, d, e, g)
                w = h / 6.0
                s0 = s0 + w * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
                s1 = s1 + w * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
                s2 = s2 + w * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
                s3 = s3 + w * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
                s4 = s4 + w * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
            out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4] = s0, s1, s2, s3, s4
        return out

    return kernel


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
    if "rk4" not in _KERNELS:
        _KERNELS["rk4"] = _build_rk4()
    x = np.ascontiguousarray(state, dtype=np.float64).reshape(-1, 5)
    t = np.ascontiguousarray(torques, dtype=np.float64).reshape(-1, 2)
    return _KERNELS["rk4"](x, t, *par, float(dt), int(substeps)).reshape(state.shape)


RULE_IDS = {"saturated_sum": 0, "most_urgent": 1, "normalised_sum": 2}


def _build_shield():
    from safety.avoidance import disc_scale, gamma_c, gradient_terms, law_terms, value_terms

    grad = numba.njit(cache=True)(gradient_terms)
    value = numba.njit(cache=True)(value_terms)
    gam = numba.njit(cache=True)(gamma_c)
    law = numba.njit(cache=True)(law_terms)
    scale = numba.njit(cache=True)(disc_scale)

    @numba.njit(cache=True)
    def kernel(u_in, rel, mask, r, R, h, mu, K, rule):
        M, E = rel.shape[0], rel.shape[1]
        P = mu.shape[0]
        out = u_in.copy()
        active = np.zeros(M, dtype=np.bool_)
        values = np.zeros((M, E))
        for q in range(M):
            j = q % P
            sx = sy = 0.0
            bx = by = 0.0
            best = -1.0
            acts = False
            for e in range(E):
                if not mask[q, e]:
                    continue
                zx, zy = rel[q, e, 0], rel[q, e, 1]
                gx, gy = grad(zx, zy, r[j, e], R[j, e], h[j, e], mu[j], K[j, e])
                g_, c_ = gam(r[j, e], R[j, e], h[j, e], mu[j])
                values[q, e] = value(zx, zy, r[j, e], R[j, e], h[j, e], mu[j], g_, c_)
                if np.sqrt(zx * zx + zy * zy) < R[j, e]:
                    acts = True
                n = np.sqrt(gx * gx + gy * gy)
                if n > best:
                    best, bx, by = n, gx, gy
                sx += gx
                sy += gy
            if not acts:
                continue
            if rule == 1:
                cx, cy = bx, by
            elif rule == 0:
                f = scale(np.sqrt(sx * sx + sy * sy), mu[j])
                cx, cy = sx * f, sy * f
            else:
                tn = np.sqrt(sx * sx + sy * sy)
                if tn > 1e-9 * best:
                    cx, cy = sx * (best / tn), sy * (best / tn)
                else:
                    cx, cy = bx, by
            ux, uy = u_in[q, 0], u_in[q, 1]
            f = scale(np.sqrt(ux * ux + uy * uy), mu[j])
            out[q, 0], out[q, 1] = law(ux, uy, cx, cy, mu[j], f)
            active[q] = True
        return out, active, values

    return kernel


def shield_inputs(u_nominal, rel, mask, r, R, h, mu_bar, K_a, rule: str):
    """Compiled form of :meth:`unicycle_env.world.World.shield_inputs` for ``(B, N, ...)``
    arrays with ``(N, E)`` gain tables: returns ``(u, active, values)``."""
    if "shield" not in _KERNELS:
        _KERNELS["shield"] = _build_shield()
    B, N, E = mask.shape
    u, active, values = _KERNELS["shield"](
        np.ascontiguousarray(u_nominal, dtype=np.float64).reshape(-1, 2),
        np.ascontiguousarray(rel, dtype=np.float64).reshape(-1, E, 2),
        np.ascontiguousarray(mask).reshape(-1, E), r, R, h,
        np.ascontiguousarray(mu_bar, dtype=np.float64), K_a, RULE_IDS[rule])
    return u.reshape(B, N, 2), active.reshape(B, N), values.reshape(B, N, E)

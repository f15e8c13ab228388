"""Optional compiled kernels (numba), each built from the package's own elementwise math.

Used when numba is importable and the environment variable ``UNICYCLE_BACKEND`` is not
``numpy``; otherwise the pure numpy path runs. The kernels call the same functions as the
numpy path (:func:`unicycle_env.dynamics.rhs_terms`), compiled for scalars, so no equation is
written twice; tests check both paths agree to 1e-12.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["enabled", "rk4_torque_hold"]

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

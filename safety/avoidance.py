"""The bounded avoidance law (16)–(18) as pure, batched functions.

Geometry: ``z_rel = ẑ_ij = z_i − ẑ_j`` is the vector from the *estimated* centre of the other
agent to the front point of the shielding vehicle [m], last axis of size 2; ``s = ‖z_rel‖``.
Radii [m]: ``r`` (avoidance), ``h = r̄ + Δ`` (inner radius of (17)), ``R`` (detection);
``mu_bar`` [m/s^2] is the vehicle's input bound and ``K_a = 4Γ(R² − r²)`` [m^4/s^2 as (18)
dimensions it; the paper's tables label it 1/s^2] comes from :mod:`safety.design`. All radii
and gains broadcast against the batch axes.

Sign of (18). The paper prints ``∂V/∂z_i = +K_a(R² − s²)/(s² − r²)³ ẑ`` and ``+mu_bar ẑ/s``;
differentiating (17) gives the opposite sign (notes §1). This module implements the true
gradient of (17), so that in the inner region the law is ``u = +mu_bar ẑ/s``, away from the
other agent (Appendix B uses exactly this). A finite-difference test guards it.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "avoidance_value",
    "avoidance_gradient",
    "clip_to_disc",
    "avoidance_law",
    "compose_gradients",
    "shielded_input",
    "RULES",
]

RULES = ("saturated_sum", "most_urgent", "normalised_sum")
"""Composition rules for several neighbours; each keeps ‖u‖ <= mu_bar and reduces to (16)
with one neighbour:

* ``saturated_sum``: ``g = Σ_j ∇V_j``, scaled back onto ``‖g‖ <= mu_bar``. Symmetric
  neighbours can cancel.
* ``most_urgent``: ``g = ∇V_j*`` for the neighbour of largest ``‖∇V_j‖`` (ties: lowest index).
* ``normalised_sum``: the direction of ``Σ_j ∇V_j`` with the magnitude ``max_j ‖∇V_j‖``; falls
  back to ``most_urgent`` when the sum cancels (``‖Σ‖ <= 1e-9 max_j ‖∇V_j‖``).
"""

_E_X = np.array([1.0, 0.0])


def _unit(z_rel: np.ndarray):
    """``(ẑ/s, s)``; at ``s = 0`` the direction is the deterministic ``[1, 0]`` (no NaN)."""
    s = np.linalg.norm(z_rel, axis=-1)
    safe = np.where(s > 0.0, s, 1.0)[..., None]
    unit = np.where((s > 0.0)[..., None], z_rel / safe, _E_X)
    return unit, s


def _gamma_c(r, R, h, mu_bar):
    r2, R2, h2 = r**2, R**2, h**2
    gamma = mu_bar * (h2 - r2) ** 3 / (4.0 * h * (R2 - h2) * (R2 - r2))
    c = gamma * (h2 - R2) ** 2 / (h2 - r2) ** 2 + mu_bar * h
    return gamma, c


def avoidance_value(z_rel: np.ndarray, r, R, h, mu_bar) -> np.ndarray:
    """Avoidance function (17) V^a [m^2/s^2], ``(...,)``.

    ``Γ (min{0, (s² − R²)/(s² − r²)})²`` for ``s >= h`` and ``−mu_bar s + c`` for ``s < h``,
    with Γ and c of Section 4.2. Non-negative, continuous, zero for ``s >= R``, at most c.
    """
    z_rel = np.asarray(z_rel, dtype=float)
    s = np.linalg.norm(z_rel, axis=-1)
    gamma, c = _gamma_c(r, R, h, mu_bar)
    s2 = s**2
    ratio = np.minimum(0.0, (s2 - R**2) / np.where(s >= h, s2 - r**2, 1.0))
    outer = gamma * ratio**2
    inner = -mu_bar * s + c
    return np.where(s >= h, outer, inner)


def avoidance_gradient(z_rel: np.ndarray, r, R, h, mu_bar, K_a) -> np.ndarray:
    """True gradient ∂V^a/∂z_i of (17) [m/s^2], ``(..., 2)`` (the sign of (18) corrected).

    ``0`` for ``s >= R``; ``−K_a (R² − s²)/(s² − r²)³ ẑ`` for ``h <= s < R``;
    ``−mu_bar ẑ/s`` for ``s < h`` (``[−mu_bar, 0]`` at ``s = 0``). ``‖∇V‖`` equals mu_bar at h,
    decreases strictly on ``(h, R)`` and vanishes at R, so ``‖∇V‖ <= mu_bar`` everywhere.
    """
    z_rel = np.asarray(z_rel, dtype=float)
    unit, s = _unit(z_rel)
    s2 = s**2
    denom = np.where(s >= h, s2 - r**2, 1.0)
    mag_outer = K_a * (R**2 - s2) * s / denom**3
    mag = np.where(s >= R, 0.0, np.where(s >= h, mag_outer, mu_bar))
    return -mag[..., None] * unit


_DISC_TOL = 1e-14


def clip_to_disc(u: np.ndarray, radius) -> np.ndarray:
    """Project u onto the disc ``‖u‖ <= radius``; exactly the identity inside it.

    Vectors within a relative ``1e-14`` of the rim are left as they are, so that the projection
    is idempotent in floating point (a projected vector's norm can round to just above radius).
    """
    u = np.asarray(u, dtype=float)
    n = np.linalg.norm(u, axis=-1)
    radius = np.asarray(radius, dtype=float)
    outside = n > radius * (1.0 + _DISC_TOL)
    scale = np.where(outside, radius / np.where(n > 0, n, 1.0), 1.0)
    return np.where(outside[..., None], u * scale[..., None], u)


def avoidance_law(u_nominal: np.ndarray, grad: np.ndarray, mu_bar) -> np.ndarray:
    """Law (9) with (16): ``u = u^o + u^a``, ``u^a = −(‖∇V‖/mu_bar) u^o − ∇V`` [m/s^2].

    ``u_nominal`` is first projected onto ``‖u^o‖ <= mu_bar`` (the hypothesis of Theorem 5.1);
    with ``‖∇V‖ <= mu_bar`` the result satisfies ``‖u‖ <= mu_bar``. When ``grad`` is zero and
    ``‖u^o‖ <= mu_bar`` the result is ``u^o`` bit for bit.
    """
    u_o = clip_to_disc(u_nominal, mu_bar)
    grad = np.asarray(grad, dtype=float)
    a = np.linalg.norm(grad, axis=-1) / np.asarray(mu_bar, dtype=float)
    return u_o * (1.0 - a)[..., None] - grad


def compose_gradients(grads: np.ndarray, mask: np.ndarray, mu_bar, rule: str = "most_urgent"):
    """Combine per-neighbour gradients ``(..., K, 2)`` into one ``(..., 2)`` with ‖·‖ <= mu_bar.

    Args:
        grads: ∇V_j for K candidate neighbours [m/s^2].
        mask: ``(..., K)`` bool, True where the neighbour is sensed (others are ignored).
        mu_bar: input bound [m/s^2], broadcasting against the batch axes ``(...)``.
        rule: one of :data:`RULES`.
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    grads = np.where(np.asarray(mask, dtype=bool)[..., None], np.asarray(grads, dtype=float), 0.0)
    norms = np.linalg.norm(grads, axis=-1)
    mu_bar = np.asarray(mu_bar, dtype=float)
    if grads.shape[-2] == 0:
        return np.zeros(grads.shape[:-2] + (2,))
    j = np.argmax(norms, axis=-1)
    urgent = np.take_along_axis(grads, j[..., None, None], axis=-2)[..., 0, :]
    if rule == "most_urgent":
        return urgent
    total = grads.sum(axis=-2)
    if rule == "saturated_sum":
        return clip_to_disc(total, mu_bar)
    biggest = np.max(norms, axis=-1)
    tn = np.linalg.norm(total, axis=-1)
    ok = tn > 1e-9 * biggest
    scaled = total * (biggest / np.where(ok, tn, 1.0))[..., None]
    return np.where(ok[..., None], scaled, urgent)


def shielded_input(u_nominal: np.ndarray, z_rel: np.ndarray, mask: np.ndarray, r, R, h, mu_bar,
                   K_a, rule: str = "most_urgent"):
    """The avoidance law (16) against K estimated neighbours.

    Args:
        u_nominal: ``(..., 2)`` tracking input u^o [m/s^2].
        z_rel: ``(..., K, 2)`` vectors ``z_i − ẑ_j`` from each estimate to the front point [m].
        mask: ``(..., K)`` True where neighbour j is sensed.
        r, R, h, K_a: design of the shielding vehicle, broadcasting against ``(..., K)``
            (a per-pair design) or ``(..., 1)``.
        mu_bar: ``(...)`` input bound [m/s^2].
        rule: composition rule, see :data:`RULES`.

    Returns:
        ``(u, grad, values)``: the applied input ``(..., 2)``, the combined gradient ``(..., 2)``
        and the per-neighbour avoidance values ``(..., K)`` (zero where masked).
    """
    mu_k = np.asarray(mu_bar, dtype=float)[..., None]
    grads = avoidance_gradient(z_rel, r, R, h, mu_k, K_a)
    values = np.where(mask, avoidance_value(z_rel, r, R, h, mu_k), 0.0)
    grad = compose_gradients(grads, mask, mu_bar, rule)
    return avoidance_law(u_nominal, grad, mu_bar), grad, values

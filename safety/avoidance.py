"""The bounded avoidance law (16)–(18) as pure, batched functions.

Geometry: ``z_rel = ẑ_ij = z_i − ẑ_j`` is the vector from the *estimated* centre of the other
agent to the front point of the shielding vehicle [m], last axis of size 2; ``s = ‖z_rel‖``.
Radii [m]: ``r`` (avoidance), ``h = r̄ + Δ`` (inner radius of (17)), ``R`` (detection);
``mu_bar`` [m/s^2] is the vehicle's input bound and ``K_a = 4Γ(R² − r²)`` [m^4/s^2 as (18)
dimensions it; the paper's tables label it 1/s^2] comes from :mod:`unicycle_env.safety.design`. All
radii and gains broadcast against the batch axes.

Sign of (18). The paper prints ``∂V/∂z_i = +K_a(R² − s²)/(s² − r²)³ ẑ`` and ``+mu_bar ẑ/s``;
differentiating (17) gives the opposite sign (notes §1). This module implements the true
gradient of (17), so that in the inner region the law is ``u = +mu_bar ẑ/s``, away from the
other agent (Appendix B uses exactly this). A finite-difference test guards it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.actions import clip_to_disc, disc_scale

__all__ = [
    "value_terms",
    "gradient_terms",
    "disc_scale",
    "law_terms",
    "gamma_c",
    "avoidance_value",
    "avoidance_gradient",
    "clip_to_disc",
    "avoidance_law",
    "compose_gradients",
    "shielded_input",
    "RULES",
    "UNSAFE_RULES",
]

RULES = ("saturated_sum", "most_urgent", "normalised_sum")
"""Composition rules for several neighbours; each keeps ‖u‖ <= mu_bar and reduces to (16)
with one neighbour:

* ``saturated_sum``: ``g = Σ_j ∇V_j``, scaled back onto ``‖g‖ <= mu_bar``. **Unsafe with
  several neighbours** (kept as a baseline; :class:`~unicycle_env.world.World` warns): gradients
  of neighbours on opposite sides cancel, so both the repulsion and the attenuation
  ``‖g‖/mu_bar`` of u^o vanish and the tracking input drives the vehicle in. Measured by
  ``unicycle certify``'s rule sweep (``crossing``, every vehicle on law (10), 500 episodes per
  N): no violation for N = 3 … 6, 4.4 % of episodes inside the avoidance region at N = 7 and
  96.6 % at N = 8 (10.6 % collide, smallest margin −0.23 m; the three rules on the same
  episodes), where ``most_urgent`` and
  ``normalised_sum`` have none.
* ``most_urgent``: ``g = ∇V_j*`` for the neighbour of largest ``‖∇V_j‖`` (ties: lowest index).
* ``normalised_sum``: the direction of ``Σ_j ∇V_j`` with the magnitude ``max_j ‖∇V_j‖``; falls
  back to ``most_urgent`` when the sum cancels (``‖Σ‖ <= 1e-9 max_j ‖∇V_j‖``).

Each is safe with several neighbours where condition (S) of Theorem M holds
(:mod:`unicycle_env.safety.neighbours`: while one entity is critical, no other within the
rule's reach — h for ``most_urgent``, R for the sums; the step's ``uncertified`` flag reports
where it fails). Outside (S) neither is safe everywhere (measured, 100 episodes unless said;
:mod:`unicycle_env.agents.resolve`'s rules above the shield): in ``swap`` N = 16
``normalised_sum`` lets 92–93 % of the episodes collide, ``most_urgent`` none; in ``goals``
N = 1,024 (one episode, the detour rule) ``most_urgent`` leaves 1.1 % of the vehicles unsafe
(at N = 128 its violations are vehicles pushed into a disc while a vehicle's gradient, whose
K_a is 28 times the static one's, is the most urgent) and ``normalised_sum`` none.
"""

UNSAFE_RULES = ("saturated_sum",)
"""Rules that break the guarantee with several neighbours (measured; see :data:`RULES`)."""


_TINY = 1e-300


def gamma_c(r: float | np.ndarray, R: float | np.ndarray, h: float | np.ndarray,
            mu_bar: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Γ and c of (17) [m^2/s^2], elementwise."""
    r2, R2, h2 = r * r, R * R, h * h
    gamma = mu_bar * (h2 - r2) ** 3 / (4.0 * h * (R2 - h2) * (R2 - r2))
    c = gamma * (h2 - R2) ** 2 / (h2 - r2) ** 2 + mu_bar * h
    return gamma, c


def value_terms(zx: float | np.ndarray, zy: float | np.ndarray, r: float | np.ndarray,
                R: float | np.ndarray, h: float | np.ndarray, mu_bar: float | np.ndarray,
                gamma: float | np.ndarray, c: float | np.ndarray) -> float | np.ndarray:
    """Avoidance function (17) from the components of ẑ_ij, elementwise (scalars or arrays),
    given Γ and c of :func:`gamma_c`.

    The one copy of (17): :func:`avoidance_value` and the compiled shield call it. Written
    without branches (masks times values) so that the same code runs in numpy and numba.
    """
    s = np.sqrt(zx * zx + zy * zy)
    s2 = s * s
    ratio = np.minimum(0.0, (s2 - R * R) / np.maximum(s2 - r * r, h * h - r * r))
    outer = gamma * ratio * ratio
    inner = -mu_bar * s + c
    near = 1.0 * (s < h)
    return (1.0 - near) * outer + near * inner


def gradient_terms(zx: float | np.ndarray, zy: float | np.ndarray, r: float | np.ndarray,
                   R: float | np.ndarray, h: float | np.ndarray, mu_bar: float | np.ndarray,
                   K_a: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
    """True gradient of (17), ``(∂V/∂z_x, ∂V/∂z_y)``, elementwise (the sign of (18) corrected).

    The one copy of the gradient: :func:`avoidance_gradient` and the compiled shield call it.
    ``0`` for ``s >= R``; ``−K_a (R² − s²)/(s² − r²)³ ẑ`` for ``h <= s < R``; ``−mu_bar ẑ/s``
    for ``s < h``, with the direction ``[1, 0]`` at ``s = 0`` (no NaN). ``s`` is
    ``hypot(z_x, z_y)``, exact where ``z_x² + z_y²`` would underflow, so ‖∇V‖ <= mu_bar holds
    to rounding for every ẑ (found by the property tests at s = 6e-157).
    """
    s = np.hypot(zx, zy)
    pos = 1.0 * (s > 0.0)
    safe = np.maximum(s, _TINY)
    ux = pos * (zx / safe) + (1.0 - pos)
    uy = pos * (zy / safe)
    s2 = s * s
    denom = np.maximum(s2 - r * r, h * h - r * r)
    outer = K_a * (R * R - s2) * s / (denom * denom * denom)
    near = 1.0 * (s < h)
    mag = (1.0 * (s < R)) * ((1.0 - near) * outer + near * mu_bar)
    return -mag * ux, -mag * uy


def avoidance_value(z_rel: ArrayLike, r: float | np.ndarray, R: float | np.ndarray,
                    h: float | np.ndarray, mu_bar: float | np.ndarray) -> float | np.ndarray:
    """Avoidance function (17) V^a [m^2/s^2], ``(...,)`` (a number for one vector).

    ``Γ (min{0, (s² − R²)/(s² − r²)})²`` for ``s >= h`` and ``−mu_bar s + c`` for ``s < h``,
    with Γ and c of Section 4.2. Non-negative, continuous, zero for ``s >= R``, at most c.
    """
    z_rel = np.asarray(z_rel, dtype=float)
    gamma, c = gamma_c(r, R, h, mu_bar)
    return value_terms(z_rel[..., 0], z_rel[..., 1], r, R, h, mu_bar, gamma, c)


def avoidance_gradient(z_rel: ArrayLike, r: float | np.ndarray, R: float | np.ndarray,
                       h: float | np.ndarray, mu_bar: float | np.ndarray, K_a: float | np.ndarray,
                       ) -> np.ndarray:
    """True gradient ∂V^a/∂z_i of (17) [m/s^2], ``(..., 2)`` (see :func:`gradient_terms`).

    ``‖∇V‖`` equals mu_bar at h, decreases strictly on ``(h, R)`` and vanishes at R, so
    ``‖∇V‖ <= mu_bar`` everywhere.
    """
    z_rel = np.asarray(z_rel, dtype=float)
    gx, gy = gradient_terms(z_rel[..., 0], z_rel[..., 1], r, R, h, mu_bar, K_a)
    return np.stack([gx, gy], axis=-1)


def avoidance_law(u_nominal: ArrayLike, grad: ArrayLike, mu_bar: ArrayLike) -> np.ndarray:
    """Law (9) with (16): ``u = u^o + u^a``, ``u^a = −(‖∇V‖/mu_bar) u^o − ∇V`` [m/s^2].

    ``u_nominal`` is first projected onto ``‖u^o‖ <= mu_bar`` (the hypothesis of Theorem 5.1);
    with ``‖∇V‖ <= mu_bar`` the result satisfies ``‖u‖ <= mu_bar``. When ``grad`` is zero and
    ``‖u^o‖ <= mu_bar`` the result is ``u^o`` bit for bit.
    """
    u = np.asarray(u_nominal, dtype=float)
    grad = np.asarray(grad, dtype=float)
    mu_bar = np.asarray(mu_bar, dtype=float)
    scale = disc_scale(np.sqrt(u[..., 0] * u[..., 0] + u[..., 1] * u[..., 1]), mu_bar)
    ux, uy = law_terms(u[..., 0], u[..., 1], grad[..., 0], grad[..., 1], mu_bar, scale)
    return np.stack([ux, uy], axis=-1)


def law_terms(ux: float | np.ndarray, uy: float | np.ndarray, gx: float | np.ndarray,
              gy: float | np.ndarray, mu_bar: float | np.ndarray, scale: float | np.ndarray,
              ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Law (9) with (16) elementwise: ``(1 − ‖∇V‖/mu_bar)·(scale·u^o) − ∇V`` [m/s^2], where
    ``scale = disc_scale(‖u^o‖, mu_bar)`` projects u^o onto the disc first.

    The one copy of (16): :func:`avoidance_law` and the compiled shield call it.
    """
    a = np.sqrt(gx * gx + gy * gy) / mu_bar
    return ux * scale * (1.0 - a) - gx, uy * scale * (1.0 - a) - gy


def compose_gradients(grads: ArrayLike, mask: ArrayLike, mu_bar: ArrayLike,
                      rule: str = "most_urgent") -> np.ndarray:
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


def shielded_input(u_nominal: ArrayLike, z_rel: ArrayLike, mask: np.ndarray, r: float | np.ndarray,
                   R: float | np.ndarray, h: float | np.ndarray, mu_bar: ArrayLike,
                   K_a: float | np.ndarray, rule: str = "most_urgent",
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

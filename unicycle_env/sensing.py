"""Sensing models: how a vehicle estimates another agent's centre, and the error bound Δ.

Assumption 4.2 of the paper: the estimate is ``ẑ_j = z_j^c + d_ij`` with ``‖d_ij‖ <= Δ_ij``. A
:class:`SensingModel` describes the error sources — delay (24), noise, quantisation, dropouts —
and :meth:`SensingModel.error_bound` gives the Δ they imply for another agent whose centroid
speed is bounded by ``other_speed`` [m/s]; :mod:`unicycle_env.safety.design` consumes it (notes §3:
Δ is derived from the model, never typed in).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

__all__ = ["SensingModel", "disc_noise_terms", "clip_norm_terms", "quantize_terms",
           "counter_uniform_terms", "counter_stream_terms", "counter_vehicle_terms",
           "counter_draw_terms", "normal_pair_terms", "DRAW_CHANNELS"]

_TINY = np.finfo(float).tiny


@dataclasses.dataclass(frozen=True)
class SensingModel:
    """Error sources of one vehicle's sensing of others.

    Attributes:
        delay: constant detection delay T_i [s]; the error is ``−∫_{t−T}^t ż_j^c`` (24).
        noise_radius: radius [m] of noise uniform in a disc (Examples 1 and 2).
        noise_std: per-axis standard deviation [m] of optional Gaussian noise, truncated in
            norm at ``noise_clip·noise_std`` so that Δ stays finite.
        noise_clip: truncation of the Gaussian noise, in standard deviations.
        quantization: grid step q [m] of the reported position (rounding per axis).
        dropout_prob: probability that a sample is lost; the last estimate is then held.
        max_dropout_time: longest hold caused by consecutive dropouts [s]; ``None`` means
            unbounded (then Δ is infinite whenever ``dropout_prob > 0``).
        sample_period: the estimate is refreshed every sample_period [s] and held between
            refreshes (0, every control period, in the paper's continuous-time analysis). The
            world refreshes every ``max(1, floor(sample_period/control_dt))`` control periods
            (``World.sample_steps``: never staler than the model) and counts
            ``max_dropout_time`` in samples.
    """

    delay: float = 0.0
    noise_radius: float = 0.0
    noise_std: float = 0.0
    noise_clip: float = 3.0
    quantization: float = 0.0
    dropout_prob: float = 0.0
    max_dropout_time: float | None = None
    sample_period: float = 0.0

    def __post_init__(self) -> None:
        names = ("delay", "noise_radius", "noise_std", "noise_clip", "quantization",
                 "sample_period", "dropout_prob", "max_dropout_time")
        for name in names:
            value = getattr(self, name)
            if value is None and name == "max_dropout_time":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                                  np.floating)):
                allowed = "None or a number" if name == "max_dropout_time" else "a number"
                raise TypeError(f"SensingModel.{name} must be {allowed} (not bool or str), got "
                                f"{value!r} ({type(value).__name__})")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"SensingModel.{name} must be a finite number >= 0, got {value!r}")
        if not (0.0 <= self.dropout_prob < 1.0):
            raise ValueError(
                f"SensingModel.dropout_prob must lie in [0, 1), got {self.dropout_prob!r}"
            )

    @property
    def staleness(self) -> float:
        """Longest age [s] of the information in an estimate: delay + hold + dropouts."""
        held = 0.0
        if self.dropout_prob > 0:
            held = math.inf if self.max_dropout_time is None else self.max_dropout_time
        return self.delay + self.sample_period + held

    def error_bound(self, other_speed: float) -> float:
        """Δ [m] for another agent whose centroid speed is at most ``other_speed`` [m/s].

        ``Δ = staleness·other_speed + noise_radius + noise_clip·noise_std + q/√2``: the delay
        term bounds ``‖∫ ż_j^c‖`` (24), a per-axis rounding errs by at most q/2 on each axis.
        Example 2: ``0.155·1.0 + 0.1 = 0.255`` m.
        """
        if not (math.isfinite(other_speed) and other_speed >= 0):
            raise ValueError(f"other_speed must be a finite number >= 0 [m/s], got {other_speed!r}")
        motion = 0.0 if other_speed == 0 else self.staleness * other_speed
        return (motion + self.noise_radius + self.noise_clip * self.noise_std
                + self.quantization * math.sqrt(0.5))


# --- the error sources, elementwise (the numpy world and the compiled step both call these) ---
def disc_noise_terms(radius: float | np.ndarray, u: float | np.ndarray, turn: float | np.ndarray,
                     ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """A point uniform in the disc of ``radius`` [m] from ``u`` and ``turn`` uniform in
    [0, 1): ``radius·√u·(cos φ, sin φ)`` at the angle ``φ = −π + 2π·turn`` [rad] (for a uniform
    ``turn`` the angle is ``rng.uniform(-π, π)``'s, bit for bit)."""
    rad = radius * np.sqrt(u)
    angle = -np.pi + (2.0 * np.pi) * turn
    return rad * np.cos(angle), rad * np.sin(angle)


def clip_norm_terms(g1: float | np.ndarray, g2: float | np.ndarray, cap: float | np.ndarray,
                    ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Gaussian noise ``g`` truncated in norm at ``cap`` [m] (radially)."""
    gn = np.sqrt(g1 * g1 + g2 * g2)
    over = 1.0 * (gn > cap)
    f = over * (cap / np.maximum(gn, _TINY)) + (1.0 - over)
    return g1 * f, g2 * f


def quantize_terms(m: float | np.ndarray, q: float | np.ndarray) -> float | np.ndarray:
    """Rounding to the grid of step ``q`` [m] (round half to even); the identity for q = 0."""
    on = 1.0 * (q > 0)
    return on * (np.rint(m / (q + (1.0 - on))) * q) + (1.0 - on) * m


# --- the random draws of the sensing errors: counter-based ----------------------------------
# A draw is a pure function of (the world's key, the step, the vehicle, the entity, the
# channel): splitmix64 (Steele, Lea & Flood, OOPSLA 2014) chained over the counters. So a pair's
# noise does not depend on which other entities are sensed, on the neighbour search, on the
# backend, or on the order of the work; only the pairs that are sensed are drawn.
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_N_CHANNELS = np.uint64(8)
_UNIT = 1.0 / 9007199254740992.0  # 2**-53

DRAW_CHANNELS = ("u", "turn", "gauss_1", "gauss_2", "drop")
"""The channels of :func:`counter_uniform_terms`, numbered in this order: the disc noise's
radius and angle draws, the two uniforms of a Gaussian pair (:func:`normal_pair_terms`), the
dropout draw."""


def counter_stream_terms(key: Any, tick: Any) -> Any:
    """The first links of :func:`counter_uniform_terms`' chain: splitmix64 of the step
    ``tick``, then of the world's ``key`` (uint64) and that; the same for every draw of one
    world and step (what a kernel computes once per world)."""
    z = np.uint64(tick) + _GOLDEN  # splitmix64 of the step
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    z = (key ^ z ^ (z >> _S31)) + _GOLDEN  # ... of the key and that
    z = (z ^ (z >> _S30)) * _MIX1
    return (z ^ (z >> _S27)) * _MIX2


def counter_vehicle_terms(stream: Any, i: Any) -> Any:
    """The next link of the chain: :func:`counter_stream_terms`' ``stream`` and vehicle ``i``
    (the same for every draw of one vehicle in one world and step)."""
    z = (stream ^ (stream >> _S31) ^ np.uint64(i)) + _GOLDEN
    z = (z ^ (z >> _S30)) * _MIX1
    return (z ^ (z >> _S27)) * _MIX2


def counter_draw_terms(vehicle: Any, e: Any, channel: Any) -> Any:
    """The last link: :func:`counter_vehicle_terms`' ``vehicle``, entity ``e`` and channel
    ``channel``, as a uniform in [0, 1) (its top 53 bits)."""
    z = (vehicle ^ (vehicle >> _S31) ^ (np.uint64(e) * _N_CHANNELS + np.uint64(channel)))
    z = z + _GOLDEN
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    z = z ^ (z >> _S31)
    return (z >> _S11) * _UNIT


def counter_uniform_terms(key: Any, tick: Any, i: Any, e: Any, channel: Any) -> Any:
    """A uniform draw in [0, 1) (53 bits) for the world's ``key`` (uint64), its step counter
    ``tick``, vehicle ``i``, entity ``e`` and channel ``channel`` (:data:`DRAW_CHANNELS`):
    splitmix64 chained over the counters (:func:`counter_stream_terms`, then
    :func:`counter_vehicle_terms`, then :func:`counter_draw_terms`). Elementwise on numpy
    arrays (uint64 ``key``, integer counters; give at least one array: numpy warns on a
    scalar's wrap-around) and compiled for numba scalars."""
    return counter_draw_terms(counter_vehicle_terms(counter_stream_terms(key, tick), i), e,
                              channel)


def normal_pair_terms(u1: float | np.ndarray, u2: float | np.ndarray,
                      ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """A standard normal pair from two uniforms in [0, 1) (Box–Muller: radius
    ``√(−2 ln(1 − u1))``, angle ``2π·u2``)."""
    rad = np.sqrt(-2.0 * np.log(1.0 - u1))
    angle = (2.0 * np.pi) * u2
    return rad * np.cos(angle), rad * np.sin(angle)

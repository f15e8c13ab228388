"""Reference trajectories for the front point, with analytic derivatives.

Every trajectory is a frozen dataclass called on an array of times ``t`` [s] and returning the
triplet ``(z_d, zd_d, zdd_d)`` of Section 2.3 — desired position [m], velocity [m/s] and
acceleration [m/s^2] — each of shape ``t.shape + (2,)``. Parameters may be arrays (one entry
per vehicle); they broadcast against ``t``, so ``Circle(radius=np.array([1.0, 2.0]))`` evaluated
at ``t`` of shape ``(T, 1)`` gives ``(T, 2, 2)``.

:func:`feasibility` checks the hypothesis of Theorem 3.1, ``‖z̈^d + k ż^d‖ <= mu_bar − G``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Protocol, cast

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "Trajectory",
    "Lissajous",
    "Circle",
    "FigureEight",
    "SetPoint",
    "WaypointPath",
    "lissajous",
    "lissajous_terms",
    "Feasibility",
    "feasibility",
]


class Trajectory(Protocol):
    """Anything that maps times [s] to ``(z_d, zd_d, zdd_d)``."""

    def __call__(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z_d, zd_d, zdd_d)`` at times ``t`` [s], each of shape ``t.shape + (2,)``."""
        ...

    @property
    def horizon(self) -> float:
        """Time span [s] over which the feasibility check must look (a period, or the end)."""
        ...


def _vec(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    return np.stack(np.broadcast_arrays(a, b), axis=-1)


def _finite_positive(name: str, value: ArrayLike) -> None:
    value = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(value)) or np.any(value <= 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def _lissajous_params(center: ArrayLike, amp: ArrayLike, freq: ArrayLike,
                      phase: ArrayLike) -> dict[str, np.ndarray]:
    arrays = [np.asarray(a, dtype=float) for a in (center, amp, freq, phase)]
    shape = np.broadcast_shapes(*(a.shape for a in arrays))
    c, a, f, p = (np.broadcast_to(x, shape) for x in arrays)
    return {"center": c, "amp": a, "freq": f, "phase": p}


def lissajous(t: ArrayLike, center: np.ndarray, amp: np.ndarray, freq: np.ndarray,
              phase: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The common form of circles, figure-eights and set-points, per axis ``a``:

    ``z_a = c_a + A_a sin(w_a t + p_a)``, ``ż_a = A_a w_a cos(w_a t + p_a)``,
    ``z̈_a = −A_a w_a² sin(w_a t + p_a)``.

    Args:
        t: times [s], shape ``S``; center [m], amp [m], freq [rad/s], phase [rad]: ``(..., 2)``
            broadcasting against ``S + (1,)``.

    Returns:
        ``(z_d, zd_d, zdd_d)`` of shape ``broadcast(S + (1,), params)``.
    """
    t = np.asarray(t, dtype=float)[..., None]
    # arrays: t has an axis (a cast, no conversion: the one copy's results as they are)
    return cast("tuple[np.ndarray, np.ndarray, np.ndarray]",
                lissajous_terms(t, center, amp, freq, phase))


def lissajous_terms(t: float | np.ndarray, center: float | np.ndarray, amp: float | np.ndarray,
                    freq: float | np.ndarray, phase: float | np.ndarray,
                    ) -> tuple[float | np.ndarray, float | np.ndarray, float | np.ndarray]:
    """:func:`lissajous` elementwise on scalars or broadcasting arrays (the one copy)."""
    arg = freq * t + phase
    s, c = np.sin(arg), np.cos(arg)
    return center + amp * s, amp * freq * c, -amp * freq * freq * s


@dataclasses.dataclass(frozen=True, eq=False)
class Lissajous:
    """General per-axis sinusoid ``z_a = c_a + A_a sin(w_a t + p_a)`` (see :func:`lissajous`).

    Attributes:
        center: c [m]; amp: A [m]; freq: w [rad/s] (>= 0); phase: p [rad]; each ``(..., 2)``.
    """

    center: tuple[float, float] = (0.0, 0.0)
    amp: tuple[float, float] = (1.0, 0.0)
    freq: tuple[float, float] = (0.1, 0.0)
    phase: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("center", "amp", "freq", "phase"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape[-1:] != (2,) or not np.all(np.isfinite(value)):
                raise ValueError(f"Lissajous.{name} must be finite with a last axis of 2, "
                                 f"got {getattr(self, name)!r}")
        if np.any(np.asarray(self.freq) < 0):
            raise ValueError(f"Lissajous.freq must be >= 0 [rad/s], got {self.freq!r}")

    @property
    def horizon(self) -> float:
        """One period [s] of the slowest non-constant axis (0 for a constant point)."""
        f = np.asarray(self.freq, dtype=float)
        f = f[f > 0]
        return float(2 * np.pi / f.min()) if f.size else 0.0

    def lissajous(self) -> dict[str, np.ndarray]:
        """The parameters of :func:`lissajous` as arrays broadcast to one shape."""
        return _lissajous_params(self.center, self.amp, self.freq, self.phase)

    def __call__(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z_d, zd_d, zdd_d)`` at times ``t`` [s]: position [m], velocity [m/s] and
        acceleration [m/s^2], each of shape ``t.shape + (2,)`` (module docstring)."""
        return lissajous(t, **self.lissajous())


@dataclasses.dataclass(frozen=True, eq=False)
class Circle:
    """Circle ``z_d = c + ρ_c [cos(ωt + ψ), sin(ωt + ψ)]`` (Example 1, Experiments 1–2).

    Attributes:
        radius: ρ_c [m] (> 0).
        omega: angular rate ω [rad/s]; negative runs clockwise (Experiment 1's second vehicle).
        center: c [m], shape ``(..., 2)``.
        phase: ψ [rad].
    """

    radius: float = 1.5
    omega: float = np.pi / 45.0
    center: tuple[float, float] = (0.0, 0.0)
    phase: float = 0.0

    def __post_init__(self) -> None:
        _finite_positive("Circle.radius", self.radius)
        if not np.all(np.isfinite(self.omega)) or np.any(np.asarray(self.omega) == 0):
            raise ValueError(
                f"Circle.omega must be finite and non-zero [rad/s], got {self.omega!r}"
            )
        for name in ("center", "phase"):
            if not np.all(np.isfinite(np.asarray(getattr(self, name), dtype=float))):
                raise ValueError(f"Circle.{name} must be finite, got {getattr(self, name)!r}")

    @property
    def horizon(self) -> float:
        """One period 2π/|ω| [s] (the longest, for arrays of ω)."""
        return float(np.max(2.0 * np.pi / np.abs(self.omega)))

    def lissajous(self) -> dict[str, np.ndarray]:
        """Parameters of :func:`lissajous` that trace this circle."""
        w, rc, ph = (np.asarray(a, dtype=float) for a in (self.omega, self.radius, self.phase))
        return _lissajous_params(self.center, _vec(rc, rc), _vec(w, w),
                                 _vec(ph + np.pi / 2, ph))

    def __call__(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z_d, zd_d, zdd_d)`` at times ``t`` [s]: position [m], velocity [m/s] and
        acceleration [m/s^2], each of shape ``t.shape + (2,)`` (module docstring)."""
        return lissajous(t, **self.lissajous())


@dataclasses.dataclass(frozen=True, eq=False)
class FigureEight:
    """Figure-eight ``z_d = c + [A sin(ωt + ψ), B sin(2(ωt + ψ))]`` (Example 2, notes §2).

    Attributes:
        A: x amplitude [m]; negative mirrors the curve (Example 2's second vehicle).
        B: y amplitude [m].
        omega: ω [rad/s] (> 0).
        center: c [m].
        phase: ψ [rad].
    """

    A: float = 3.0
    B: float = 1.5
    omega: float = np.pi / 230.0
    center: tuple[float, float] = (0.0, 0.0)
    phase: float = 0.0

    def __post_init__(self) -> None:
        _finite_positive("FigureEight.omega", self.omega)
        for name in ("A", "B"):
            value = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(value)) or np.any(value == 0):
                raise ValueError(
                    f"FigureEight.{name} must be finite and non-zero [m], got {value!r}"
                )

    @property
    def horizon(self) -> float:
        """One period 2π/ω [s] (the longest, for arrays of ω)."""
        return float(np.max(2.0 * np.pi / np.asarray(self.omega)))

    def lissajous(self) -> dict[str, np.ndarray]:
        """Parameters of :func:`lissajous` that trace this figure-eight."""
        w, ph = np.asarray(self.omega, dtype=float), np.asarray(self.phase, dtype=float)
        return _lissajous_params(self.center, _vec(self.A, self.B), _vec(w, 2 * w),
                                 _vec(ph, 2 * ph))

    def __call__(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z_d, zd_d, zdd_d)`` at times ``t`` [s]: position [m], velocity [m/s] and
        acceleration [m/s^2], each of shape ``t.shape + (2,)`` (module docstring)."""
        return lissajous(t, **self.lissajous())


@dataclasses.dataclass(frozen=True, eq=False)
class SetPoint:
    """Constant reference ``z_d = p``, ``ż_d = z̈_d = 0`` (Theorem 3.2, Experiment 3).

    Attributes:
        point: p [m], shape ``(..., 2)``.
    """

    point: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not np.all(np.isfinite(np.asarray(self.point, dtype=float))):
            raise ValueError(f"SetPoint.point must be finite [m], got {self.point!r}")

    @property
    def horizon(self) -> float:
        """0 [s]: a constant reference needs no time span."""
        return 0.0

    def lissajous(self) -> dict[str, np.ndarray]:
        """Parameters of :func:`lissajous` for a constant point (zero amplitudes)."""
        p = np.asarray(self.point, dtype=float)
        zero = np.zeros_like(p)
        return _lissajous_params(p, zero, zero, zero)

    def __call__(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z_d, zd_d, zdd_d)`` at times ``t`` [s]: position [m], velocity [m/s] and
        acceleration [m/s^2], each of shape ``t.shape + (2,)`` (module docstring)."""
        return lissajous(t, **self.lissajous())


@dataclasses.dataclass(frozen=True, eq=False)
class WaypointPath:
    """A smooth path through waypoints: piecewise quintic Hermite, C² with analytic derivatives.

    The path starts at rest at the first waypoint at ``t = t0``, passes every interior waypoint
    with the Catmull–Rom velocity and zero acceleration, and stops at the last waypoint, where
    it stays. Segment durations follow the chord length divided by ``speed``.

    Attributes:
        waypoints: ``(W, 2)`` points [m], W >= 2.
        speed: nominal speed [m/s] (> 0) that sets the segment durations.
        t0: start time [s].
    """

    waypoints: tuple = ((0.0, 0.0), (1.0, 0.0))
    speed: float = 0.1
    t0: float = 0.0
    if TYPE_CHECKING:  # set by __post_init__: waypoints [m], knot times [s], velocities [m/s]
        _pts: np.ndarray = dataclasses.field(init=False, repr=False)
        _knots: np.ndarray = dataclasses.field(init=False, repr=False)
        _vel: np.ndarray = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.waypoints, dtype=float)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise ValueError(
                "WaypointPath.waypoints must be a finite (W >= 2, 2) array [m], "
                f"got shape {pts.shape}"
            )
        _finite_positive("WaypointPath.speed", self.speed)
        chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.any(chords <= 0):
            raise ValueError("WaypointPath.waypoints must not repeat a point consecutively")
        knots = self.t0 + np.concatenate([[0.0], np.cumsum(chords / self.speed)])
        vel = np.zeros_like(pts)
        vel[1:-1] = (pts[2:] - pts[:-2]) / (knots[2:] - knots[:-2])[:, None]
        object.__setattr__(self, "_pts", pts)
        object.__setattr__(self, "_knots", knots)
        object.__setattr__(self, "_vel", vel)

    @property
    def horizon(self) -> float:
        """From ``t0`` to the arrival at the last waypoint [s]."""
        return float(self._knots[-1] - self.t0)

    def __call__(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(z_d, zd_d, zdd_d)`` at times ``t`` [s]: position [m], velocity [m/s] and
        acceleration [m/s^2], each of shape ``t.shape + (2,)`` (module docstring)."""
        t = np.asarray(t, dtype=float)
        knots, pts, vel = self._knots, self._pts, self._vel
        tc = np.clip(t, knots[0], knots[-1])
        i = np.clip(np.searchsorted(knots, tc, side="right") - 1, 0, len(knots) - 2)
        dur = (knots[i + 1] - knots[i])[..., None]
        s = ((tc - knots[i])[..., None]) / dur
        p0, p1, v0, v1 = pts[i], pts[i + 1], vel[i] * dur, vel[i + 1] * dur
        # Quintic Hermite basis with zero end accelerations, and its first two derivatives in s.
        s2, s3, s4, s5 = s**2, s**3, s**4, s**5
        h00 = 1 - 10 * s3 + 15 * s4 - 6 * s5
        h10 = s - 6 * s3 + 8 * s4 - 3 * s5
        h01 = 10 * s3 - 15 * s4 + 6 * s5
        h11 = -4 * s3 + 7 * s4 - 3 * s5
        d00 = -30 * s2 + 60 * s3 - 30 * s4
        d10 = 1 - 18 * s2 + 32 * s3 - 15 * s4
        d11 = -12 * s2 + 28 * s3 - 15 * s4
        a00 = -60 * s + 180 * s2 - 120 * s3
        a10 = -36 * s + 96 * s2 - 60 * s3
        a11 = -24 * s + 84 * s2 - 60 * s3
        z = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        zd = (d00 * (p0 - p1) + d10 * v0 + d11 * v1) / dur
        zdd = (a00 * (p0 - p1) + a10 * v0 + a11 * v1) / dur**2
        outside = ((t < knots[0]) | (t > knots[-1]))[..., None]
        return z, np.where(outside, 0.0, zd), np.where(outside, 0.0, zdd)


@dataclasses.dataclass(frozen=True)
class Feasibility:
    """Result of the Theorem 3.1 check ``max_t ‖z̈^d + k ż^d‖ <= mu_bar − G``.

    Attributes:
        feasible: whether the bound holds at every checked time.
        worst_value: ``max_t ‖z̈^d + k ż^d‖`` [m/s^2].
        worst_time: the time [s] at which it is attained.
        limit: ``mu_bar − G`` [m/s^2].
    """

    feasible: bool
    worst_value: float
    worst_time: float
    limit: float

    @property
    def margin(self) -> float:
        """``limit − worst_value`` [m/s^2]; negative when infeasible."""
        return self.limit - self.worst_value


def feasibility(traj: Trajectory, k: float, mu_bar: float, G: float, *, t0: float = 0.0,
                horizon: float | None = None, samples: int = 20001) -> Feasibility:
    """Check Theorem 3.1's hypothesis on a dense grid of ``samples`` times over the horizon.

    Args:
        traj: a single (non-batched) trajectory.
        k: damping gain [1/s]; mu_bar: input bound [m/s^2]; G: tracking-law bound [m/s^2].
        t0: first time [s]; horizon: span [s] (defaults to ``traj.horizon``, one period).
    """
    if not 0 < G <= mu_bar:
        raise ValueError(f"G must lie in (0, mu_bar = {mu_bar:.6g}] m/s^2 (P2), got {G!r}")
    span = traj.horizon if horizon is None else horizon
    t = t0 + np.linspace(0.0, span, samples) if span > 0 else np.array([t0])
    _, zd, zdd = traj(t)
    norm = np.linalg.norm(zdd + k * zd, axis=-1)
    i = int(np.argmax(norm))
    limit = float(mu_bar - G)
    return Feasibility(bool(norm[i] <= limit), float(norm[i]), float(t[i]), limit)

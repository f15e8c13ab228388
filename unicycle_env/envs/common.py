"""What the single-agent and multi-agent envs share: episode ends and the info dict."""

from __future__ import annotations

import numpy as np

from ..world import World

__all__ = ["terminal_flags", "step_info"]


def terminal_flags(out: dict[str, np.ndarray]) -> np.ndarray:
    """``(B, N)`` termination of each vehicle: contact, leaving the arena, or over-speed."""
    return out["contact"] | out["out_of_arena"] | out["overspeed"]


def step_info(world: World, out: dict[str, np.ndarray], terms: dict[str, np.ndarray], b: int,
              i: int) -> dict:
    """The info dict of vehicle ``i`` in world ``b`` after a step (plain Python types)."""
    u, u_nom = out["u"][b, i], out["u_nominal"][b, i]
    rel = world.estimated_offsets()[b, i]
    sensed = world.sensed[b, i]
    nearest = float(np.linalg.norm(rel[sensed], axis=-1).min()) if sensed.any() else np.inf
    values = out["avoidance_values"][b, i]
    return {
        "reward_terms": {k: float(v[b, i]) for k, v in terms.items()},
        "cost": float(out["cost"][b, i]),
        "min_distance": float(out["min_distance"][b, i]),
        "tracking_error": float(out["tracking_error"][b, i]),
        "wheel_torques": out["torques"][b, i].copy(),
        "saturated": bool(out["saturated"][b, i]),
        "contact": bool(out["contact"][b, i]),
        "time": float(world.t[b]),
        "shield": {
            "active": bool(out["shield_active"][b, i]),
            "u_nominal": u_nom.copy(),
            "u": u.copy(),
            "intervention": float(np.linalg.norm(u - u_nom)),
            "V": float(values.max()) if values.size else 0.0,
            "nearest_estimate": nearest,
        },
    }

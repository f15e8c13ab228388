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
    from safety.shield import shield_info

    diag = {"u": out["u"], "u_nominal": out["u_nominal"], "active": out["shield_active"],
            "values": out["avoidance_values"], "nearest": out["nearest_estimate"]}
    return {
        "reward_terms": {k: float(v[b, i]) for k, v in terms.items()},
        "cost": float(out["cost"][b, i]),
        "min_distance": float(out["min_distance"][b, i]),
        "tracking_error": float(out["tracking_error"][b, i]),
        "wheel_torques": out["torques"][b, i].copy(),
        "saturated": bool(out["saturated"][b, i]),
        "contact": bool(out["contact"][b, i]),
        "time": float(world.t[b]),
        "shield": shield_info(diag, b, i),
    }

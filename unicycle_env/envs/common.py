"""What the single-agent and multi-agent envs share: episode ends and the info dict."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..world import World

__all__ = ["terminal_flags", "step_info", "RenderingMixin"]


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
        "reward_terms": {k: v[b, i].item() for k, v in terms.items()},
        "cost": float(out["cost"][b, i]),
        "min_distance": out["min_distance"][b, i].item(),
        "tracking_error": out["tracking_error"][b, i].item(),
        "wheel_torques": out["torques"][b, i].copy(),
        "saturated": bool(out["saturated"][b, i]),
        "contact": bool(out["contact"][b, i]),
        "time": world.t[b].item(),
        "shield": shield_info(diag, b, i),
    }


class RenderingMixin:
    """What both envs share: option checks, and ``render()``/``close()`` through a lazily built
    :class:`..render.Renderer` of world 0 (needs ``self.world``, ``self.render_mode`` and
    ``self._renderer``)."""

    def _check_options(self, action_type, render_mode, scenario, scenario_options):
        from ..actions import ACTION_TYPES
        from ..scenarios import make_scenario

        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        return make_scenario(scenario, **scenario_options)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        if self._renderer is None:
            from ..render import Renderer

            self._renderer = Renderer(self.world, mode=self.render_mode)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

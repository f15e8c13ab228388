"""What the single-agent and multi-agent envs share: episode ends and the info dict."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..world import World

__all__ = ["terminal_flags", "step_infos", "shield_dicts", "agent_mask", "scenario_shields",
           "RenderingMixin"]


def agent_mask(agents, names) -> np.ndarray:
    """``(N,)`` bools of the agents ``agents`` names among ``names``: ``None`` (all), one agent
    name, or a set, frozenset, list or tuple of names. Other types raise ``TypeError``, unknown
    names ``ValueError`` listing the agents."""
    names = list(names)
    if isinstance(agents, str):
        agents = (agents,)  # one name, not its letters
    allowed = ("shielded_agents must be None (all), an agent name or a set/list/tuple of agent "
               f"names ({', '.join(names)})")
    if agents is not None and not isinstance(agents, (set, frozenset, list, tuple)):
        raise TypeError(f"{allowed}, got {type(agents).__name__}")
    wrong = [a for a in (agents or ()) if not isinstance(a, str)]
    if wrong:
        raise TypeError(f"{allowed}, got non-str entries {wrong!r}")
    chosen = set(names if agents is None else agents)
    unknown = chosen - set(names)
    if unknown:
        raise ValueError(f"shielded_agents names {sorted(unknown)} are not agents; allowed: "
                         f"{', '.join(names)}")
    return np.array([n in chosen for n in names], dtype=bool)


def terminal_flags(out: dict[str, np.ndarray]) -> np.ndarray:
    """``(B, N)`` termination of each vehicle: contact, leaving the arena, or over-speed."""
    return out["contact"] | out["out_of_arena"] | out["overspeed"]


def scenario_shields(scenario) -> np.ndarray:
    """``(N,)`` the shield flags a scenario gives its vehicles (its structure is fixed, so the
    episode :class:`~unicycle_env.world.World` samples for it, from ``default_rng(0)``, tells)."""
    return np.array([a.shield for a in scenario.sample(np.random.default_rng(0)).agents],
                    dtype=bool)


def step_infos(world: World, out: dict[str, np.ndarray], terms: dict[str, np.ndarray],
               b: int, vehicles=None) -> list[dict]:
    """The info dicts (plain Python types) of ``vehicles`` (default all) in world ``b`` after a
    step; see the Info section of :class:`~unicycle_env.envs.single.TrackingEnv`."""
    idx = range(world.N) if vehicles is None else vehicles
    col = {k: out[k][b].tolist() for k in ("cost", "min_distance", "tracking_error",
                                           "saturated", "contact", "shield_active",
                                           "nearest_estimate", "overspeed", "out_of_arena")}
    rew = {k: v[b].tolist() for k, v in terms.items()}
    shields = shield_dicts(out["u"][b], out["u_nominal"][b], out["shield_active"][b],
                           {k: v[b] for k, v in out["shield_diagnostics"].items()},
                           out["nearest_estimate"][b])
    t = world.t[b].item()
    return [{"reward_terms": {k: r[i] for k, r in rew.items()},
             "cost": float(col["cost"][i]), "min_distance": col["min_distance"][i],
             "tracking_error": col["tracking_error"][i],
             "wheel_torques": out["torques"][b, i].copy(),
             "saturated": col["saturated"][i], "contact": col["contact"][i],
             "overspeed": col["overspeed"][i], "out_of_arena": col["out_of_arena"][i],
             "requested_torques": out["requested_torques"][b, i].copy(), "time": t,
             "shield": shields[i]}
            for i in idx]


def shield_dicts(u, u_nominal, active, diagnostics, nearest) -> list[dict]:
    """``info["shield"]`` of each vehicle from ``(N, 2)`` inputs u and u^o [m/s^2], ``(N,)``
    flags, the filter's named ``(N,)`` diagnostics (such as ``V``, the paper's law's largest
    avoidance value (17) [m^2/s^2]) and ``(N,)`` nearest estimated distances [m]: ``active``,
    ``u_nominal``, ``u``, ``intervention`` ‖u − u^o‖ [m/s^2], ``nearest_estimate`` and the
    diagnostics."""
    gap = np.sqrt(((u - u_nominal) ** 2).sum(axis=-1)).tolist()
    extra = {k: np.asarray(v).tolist() for k, v in diagnostics.items()}
    act, near = np.asarray(active).tolist(), np.asarray(nearest).tolist()
    return [{"active": act[i], "u_nominal": u_nominal[i].copy(), "u": u[i].copy(),
             "intervention": gap[i], "nearest_estimate": near[i],
             **{k: v[i] for k, v in extra.items()}}
            for i in range(len(gap))]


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

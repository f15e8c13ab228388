"""What the envs share: option checks, agent masks, rendering, and the infos (from
:mod:`unicycle_env.world.columns`, the one place they are built)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np

from ..world.columns import (
    INFO_FORMATS,
    NESTED,
    StepInfo,
    StepOutput,
    check_info_format,
    info_arrays,
    nest_info,
    vehicle_infos,
)

if TYPE_CHECKING:
    from ..render import Renderer
    from ..scenarios.base import ScenarioFamily
    from ..world import World
    from ..world.shielding import Shielding

__all__ = ["StepInfo", "StepOutput", "INFO_FORMATS", "NESTED", "check_info_format", "nest_info",
           "vehicle_infos", "info_arrays", "agent_mask", "RenderingMixin", "use_filter"]


class _FilterUser(Protocol):
    """What :func:`use_filter` needs of an env: its world and its ``_use(shielding)``."""

    world: World

    def _use(self, shielding: Shielding) -> None: ...


def use_filter(env: _FilterUser, shielding: Shielding) -> None:
    """Make ``shielding`` (:func:`~unicycle_env.world.who_shields`) the filter of ``env``'s
    world and ``env``'s switches (``env._use``), all or nothing: when either refuses (e.g. a
    filter switched on at ``k·control_dt > 1``) the env keeps the filter and switches it had."""
    old = env.world.filter
    env.world.set_filter(shielding.filter)
    try:
        env._use(shielding)
    except BaseException:
        env.world.set_filter(old)
        raise


def agent_mask(agents: str | Iterable[str] | None, names: Iterable[str]) -> np.ndarray:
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


class RenderingMixin:
    """What both envs share: option checks, and ``render()``/``close()`` through a lazily built
    :class:`..render.Renderer` of world 0 (needs ``self.world``, ``self.render_mode`` and
    ``self._renderer``)."""

    world: World
    render_mode: str | None
    metadata: dict[str, Any]
    _renderer: Renderer | None

    def _check_options(self, action_type: str, render_mode: str | None,
                       scenario: str | ScenarioFamily,
                       scenario_options: Mapping[str, Any]) -> ScenarioFamily:
        from ..actions import ACTION_TYPES
        from ..scenarios import make_scenario

        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        return make_scenario(scenario, **scenario_options)

    def render(self) -> np.ndarray | None:
        """The frame of world 0 as an RGB array (``render_mode="rgb_array"``), or drawn in a
        window (``"human"``: None); None with a warning without a ``render_mode``."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        if self._renderer is None:
            from ..render import Renderer

            self._renderer = Renderer(self.world, mode=self.render_mode)
        return self._renderer.render()

    def close(self) -> None:
        """Close the renderer's window, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

"""Gymnasium single-agent env: one torque-limited unicycle tracking a reference."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike

from unicycle_env.safety.base import NoFilter, SafetyFilter, ShieldSpec

from ..actions import check_action
from ..scenarios.base import ScenarioFamily
from ..world import RewardWeights, World, scenario_flags, who_shields
from ..world.columns import vehicle_infos, vehicle_steps
from ..world.observations import ObservationLayout
from ..world.shielding import Shielding
from ._checks import ResetNeeded, check_options, check_seed, reward_options
from .common import RenderingMixin, check_info_format, use_filter

__all__ = ["TrackingEnv", "make_tracking_env"]


class TrackingEnv(RenderingMixin, gym.Env):
    """Trajectory tracking with a torque-limited unicycle (the paper's vehicle (1)).

    ## Description
    The ego vehicle (vehicle 0 of the scenario) must drive its front point z (4) along a
    reference z^d(t) while staying clear of static obstacles, scripted movers and the scenario's
    other vehicles, which follow their references with the analytic law (10) and their own
    avoidance settings. It senses others only within its detection radius R, with the delays,
    noise, quantisation and dropouts of its sensing model. With a shield (``shield=True`` or
    ``"avoidance"``: the bounded avoidance law (16)–(18); or any registered
    :class:`unicycle_env.safety.SafetyFilter`, by name or instance) the filter sits between the
    action and the wheels inside the env's own step, fed only by the ego's estimates.

    ## Action Space
    ``Box(-1, 1, (2,), float32)``; out-of-range values are clipped to the box (NaN, inf or a
    wrong shape raise ``ValueError``).

    | action_type | meaning | unit |
    |---|---|---|
    | ``"acceleration"`` (default) | u = mu_bar·a‖a‖_∞/‖a‖₂, the input u of (6) | m/s^2 |
    | ``"wheel_torque"`` | [τ_L, τ_R] = a·M | N m |

    The acceleration map sends the square [−1, 1]² radially onto the disc ‖u‖ <= mu_bar.

    ## Observation Space
    ``Box(low, high, (16 + 4K,), float32)`` with finite bounds, K = ``n_neighbours``:

    | index | name | unit |
    |---|---|---|
    | 0-1 | tracking error z − z^d | m |
    | 2-3 | reference velocity ż^d | m/s |
    | 4-5 | reference acceleration z̈^d | m/s^2 |
    | 6-7 | front-point velocity ż | m/s |
    | 8-9 | cos φ, sin φ | - |
    | 10 | linear speed v | m/s |
    | 11 | angular speed ω | rad/s |
    | 12 | k | 1/s |
    | 13 | mu_bar | m/s^2 |
    | 14 | G | m/s^2 |
    | 15 | kappa | 1/s^2 |
    | 16+4j, 17+4j | j-th nearest sensed estimate minus z | m |
    | 18+4j | present flag | - |
    | 19+4j | moving flag | - |

    ## Rewards
    ``r = −w_tracking ‖z − z^d‖ − w_effort (‖u‖/mu_bar)² − w_safety·cost − w_contact·contact``,
    each term in ``info["reward_<term>"]`` (weights: :class:`~unicycle_env.world.RewardWeights`).

    ## Starting State
    The scenario's: fixed for the paper scenarios, drawn from the env's RNG for generators.

    ## Episode End
    - Termination: the ego's body touches another body; its front point leaves the arena; it
      exceeds twice the speed bounds of Lemma 2.1 (never under acceleration actions, which
      keep Lemma 2.1 exactly for ``k·control_dt <= 1``; raw wheel torques can get there, since
      (1) has no friction — see :data:`unicycle_env.world.SPEED_LIMIT_FACTOR`).
    - Truncation: the time limit set at registration (``max_episode_steps``); the env itself
      never truncates.
    - After termination, before the first ``reset()`` and after ``close()``, ``step()`` raises
      :class:`~unicycle_env.envs._checks.ResetNeeded` (a ``gymnasium.error.ResetNeeded`` and a
      ``ValueError``) until ``reset()``. The time limit is Gymnasium's ``TimeLimit`` wrapper,
      which the env cannot see: a step past its truncation is not refused.

    ## Reset
    ``reset(seed=None, options=None)``: ``seed`` an int >= 0 or None (``TypeError`` for other
    types, ``ValueError`` if negative); ``options`` None or a dict (``TypeError`` otherwise),
    and the env takes no option keys (``ValueError`` for any).

    ## Info
    Flat and numeric, the same keys at ``reset()`` (the start's measurements, zero inputs, zero
    rewards) and at every step: ``reward_tracking``, ``reward_effort``, ``reward_safety``,
    ``reward_contact`` (the reward's terms), ``cost`` (1.0 while any true distance
    ‖z − z_j^c‖ < r), ``min_distance`` [m], ``tracking_error`` [m], ``wheel_torques`` [N m]
    (applied), ``requested_torques`` [N m] (asked for, the shield's request included; beyond
    ±M when ``saturated``), ``saturated``, ``contact``, ``overspeed`` and ``out_of_arena`` (the
    termination reasons), ``uncertified`` (the period was outside what the vehicle's
    certificate covers: :mod:`unicycle_env.safety.neighbours`), ``shield_active``,
    ``shield_u_nominal``, ``shield_u`` [m/s^2],
    ``shield_intervention`` ‖u − u^o‖ [m/s^2], ``shield_nearest_estimate`` [m] (inf when
    nothing is sensed), ``shield_<name>`` for the filter's own diagnostics (such as
    ``shield_V`` of the paper's law [m^2/s^2]), ``time`` [s]. Numbers are ``np.float64``,
    flags 0-d bool arrays, 2-vectors arrays of their own (never views of the world's state).
    The dict is a :class:`~unicycle_env.world.columns.StepInfo`, a ``dict`` whose deep copy
    shares the (immutable) numbers. ``info_format="nested"`` groups the ``reward_``
    and ``shield_`` keys as dicts ``info["reward_terms"]`` and ``info["shield"]``.

    ## Arguments
    ``scenario`` (name or object, default ``"paper-example1"``; generator options as extra
    keywords), ``shield`` (the ego's safety filter, :func:`unicycle_env.safety.base.make_filter`:
    default ``False``/``"none"`` as in ``multi_v0``; ``True``/``"avoidance"`` is the paper's law;
    who shields follows :mod:`unicycle_env.world.shielding`: the scenario's shielding vehicles run
    it, the ego among them, and the scenario's other vehicles keep their shields, with the
    paper's law when the ego's is ``"none"``), ``action_type``, ``n_neighbours`` (K, default 4),
    ``control_dt`` [s] (0.02; with a shield at most ``1/k``, the sampled-data bound of
    :mod:`unicycle_env.safety.design`), ``substeps`` (4, at most
    :data:`~unicycle_env.world.MAX_SUBSTEPS`), ``rule`` (several-neighbour composition;
    ``"saturated_sum"`` is unsafe with several neighbours and warns),
    ``reward_weights`` (a :class:`~unicycle_env.world.RewardWeights` or a dict of some of its
    names), ``constrained`` (the constrained-RL configuration: the reward without the safety
    and contact terms, a contact charged as ``info["cost"]`` instead of ending the episode;
    default False), ``render_mode``, ``info_format`` (``"flat"``, default, or ``"nested"``). Wrong
    types raise ``TypeError``, wrong values ``ValueError``.

    ## Version History
    - v0: initial version.

    ## Example
    >>> import gymnasium as gym, unicycle_env
    >>> env = gym.make("unicycle_env/Tracking-v0", scenario="paper-example1", shield=True)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape
    (32,)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> sorted(k for k in info if k.startswith("reward_"))
    ['reward_contact', 'reward_effort', 'reward_safety', 'reward_tracking']
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 25}

    def __init__(self, scenario: str | ScenarioFamily = "paper-example1", *,
                 action_type: str = "acceleration", n_neighbours: int = 4,
                 control_dt: float = 0.02, substeps: int = 4, rule: str = "most_urgent",
                 reward_weights: RewardWeights | Mapping[str, float] | None = None,
                 constrained: bool = False,
                 render_mode: str | None = None, shield: ShieldSpec = False,
                 info_format: str = "flat", **scenario_options: Any) -> None:
        self.info_format = check_info_format(info_format)
        self.scenario = self._check_options(action_type, render_mode, scenario,
                                            scenario_options)
        flags = scenario_flags(self.scenario)
        self._learners = np.arange(len(flags)) == 0  # the ego; the others run law (10)
        # Who shields: the rule of unicycle_env.world.shielding, as every entry point.
        shielding = who_shields(flags, shield, self._learners)
        self.world = World(self.scenario, 1, control_dt=control_dt, substeps=substeps,
                           shield=shielding.filter, shielded_agents=shielding.on, rule=rule,
                           **reward_options(constrained, reward_weights))
        self.action_type = action_type
        self.layout = ObservationLayout(self.world, n_neighbours)
        self.observation_space = gym.spaces.Box(self.layout.low[0], self.layout.high[0],
                                                dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / control_dt))}
        self._renderer = None
        self._action = np.zeros((1, self.world.N, 2))
        torque = self._learners & (action_type == "wheel_torque")  # the others act in u
        torque.flags.writeable = False
        self._torque = torque
        self._use(shielding)
        self._stopped: str | None = "before reset()"  # why step() is refused (None: it is not)

    def _use(self, shielding: Shielding) -> None:
        """Step with the shielding of :func:`~unicycle_env.world.who_shields`: the ego's filter
        on when one was chosen (the scripted vehicles keep theirs), switches made once."""
        self._switches = self.world.switches(torque=self._torque,
                                             shielded=shielding.flags(shielding.learners_shield),
                                             background=~self._learners)
        self._shielding = shielding  # (after the switches: they may refuse)

    def set_safety_filter(self, shield: ShieldSpec) -> None:
        """Give the ego the filter ``shield`` (:func:`unicycle_env.safety.base.make_filter`), inside
        this env's own step (what :class:`~unicycle_env.envs.shield.ShieldWrapper` does)."""
        shielding = who_shields(scenario_flags(self.scenario), shield, self._learners)
        use_filter(self, shielding)

    @property
    def torque_mask(self) -> np.ndarray:
        """``(N,)`` the vehicles that act in wheel torques (the ego with
        ``action_type="wheel_torque"``; read-only)."""
        return self._torque

    @property
    def shielded(self) -> bool:
        """Whether this env's own :meth:`step` applies the ego's shield."""
        return self._shielding.learners_shield

    @property
    def safety_filter(self) -> SafetyFilter:
        """The ego's :class:`unicycle_env.safety.SafetyFilter`
        (:class:`~unicycle_env.safety.base.NoFilter` when unshielded)."""
        return self.world.filter if self.shielded else NoFilter()

    def reset(self, *, seed: int | None = None, options: dict | None = None,
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: a new sample of the scenario from the env's generator (seeded by
        ``seed``); returns the ego's observation and info. ``options`` must be None or ``{}``."""
        seed = check_seed(seed)
        check_options(options, where="TrackingEnv.reset()")
        super().reset(seed=seed)
        self.world.reset(self.np_random)
        self._stopped = None
        if self._renderer is not None:
            self._renderer.reset()
        obs = self.layout.build()[0, 0]
        return obs, vehicle_infos(self.world.idle_output(), 0, (0,), self.info_format)[0]

    def step(self, action: ArrayLike,
             ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control period with the ego's ``action`` in ``[-1, 1]²`` (clipped; the others
        run law (10)): ``(obs, reward, terminated, truncated, info)``."""
        if self._stopped is not None:
            raise ResetNeeded(f"step() called {self._stopped}; call reset() to start an episode")
        self._action[0, 0] = check_action(action, (2,), clip=False)  # the world clips
        out = self.world.advance(self._action, self.np_random, self._switches, self.layout)
        assert out.obs is not None  # (the step was given the layout)
        rewards, terminal = vehicle_steps(out, 0, (0,))
        terminated = terminal[0]
        info = vehicle_infos(out, 0, (0,), self.info_format)[0]
        if terminated:
            self._stopped = "after the episode terminated"
        if self.render_mode == "human":
            self.render()
        elif self._renderer is not None:
            self._renderer.record()
        return out.obs[0, 0], rewards[0], terminated, False, info

    def close(self) -> None:
        """Release the renderer; ``step()`` is refused until the next ``reset()``."""
        super().close()
        self._stopped = "after close()"


def make_tracking_env(**kwargs: Any) -> gym.Env:
    """Entry point of ``unicycle_env/Tracking-v0``: a :class:`TrackingEnv` (its ``shield``
    argument puts the filter inside the env's own step)."""
    return TrackingEnv(**kwargs)

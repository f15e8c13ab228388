"""What the single-agent and multi-agent envs share: episode ends and the info dict."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np

from safety.base import intervention_terms

from .. import _accel
from .._accel import (
    B_ACTIVE,
    B_ARENA,
    B_CONTACT,
    B_COST,
    B_SAT,
    B_SPEED,
    F_DMIN,
    F_INTERV,
    F_NEAR,
    F_REQ,
    F_REWARD,
    F_TQ,
    F_TRACK,
    F_U,
    F_UNOM,
)
from ..world import StepFlags, World

__all__ = ["StepInfo", "terminal_flags", "step_infos", "env_step", "step_output",
           "remembered_flags",
           "column_infos", "reset_infos",
           "info_arrays", "nest_info", "put_shield_info", "shield_arrays", "vehicle_rows",
           "check_info_format", "INFO_FORMATS", "agent_mask", "scenario_shields",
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


INFO_FORMATS = ("flat", "nested")
"""``info_format`` values of the single and multi-agent envs: ``"flat"`` (the default) gives one
number or fixed-size array per key, the same keys at reset and at every step (what TorchRL's
wrappers and BenchMARL read); ``"nested"`` groups the reward terms under ``reward_terms`` and the
shield's keys under ``shield`` (dicts)."""

NESTED = {"reward": "reward_terms", "shield": "shield"}
"""Flat key prefixes and the nested dict each one becomes: ``shield_active`` is
``info["shield"]["active"]``, ``reward_tracking`` is ``info["reward_terms"]["tracking"]``."""


_SHARED = frozenset({np.float64, float, int, bool, str, np.bool_, type(None)})
"""Immutable value types a :class:`StepInfo`'s deep copy shares instead of copying."""


class StepInfo(dict):
    """The info dict of one vehicle's step (a plain ``dict`` to every reader) whose deep copy
    is quick: ``copy.deepcopy`` of a dict of numpy scalars goes through numpy's
    ``__deepcopy__`` once per value, and Stable-Baselines3's ``DummyVecEnv`` deep-copies every
    env's info at every step (15 % of a PPO run's time on this env, measured). Immutable
    numbers are shared, numeric arrays copied (once each, as ``deepcopy`` keeps aliases),
    anything else deep-copied as usual."""

    __slots__ = ()

    def __deepcopy__(self, memo):
        new = type(self)(self)  # the shared values; the others replaced below
        memo[id(self)] = new
        for key, value in self.items():
            kind = type(value)
            if kind in _SHARED:
                continue
            if kind is np.ndarray and value.dtype.kind != "O":  # numbers: a copy (once)
                dup = memo.get(id(value))
                if dup is None:
                    dup = memo[id(value)] = value.copy()
                new[key] = dup
            else:
                new[key] = copy.deepcopy(value, memo)
        return new


def check_info_format(value) -> str:
    """``value`` if it is one of :data:`INFO_FORMATS`, else ``ValueError`` naming them."""
    if not isinstance(value, str) or value not in INFO_FORMATS:
        raise ValueError(f"info_format must be one of {INFO_FORMATS}, got {value!r}")
    return value


def info_arrays(world: World, out: dict[str, np.ndarray],
                terms: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The flat infos of every vehicle of every world after a step (or at reset, from
    :meth:`~unicycle_env.world.World.idle_output`): ``(B, N)`` arrays, ``(B, N, 2)`` for the
    torques and the inputs. The keys, in every env (see the Info section of
    :class:`~unicycle_env.envs.single.TrackingEnv`): ``time`` [s], ``cost`` (1.0 while any true
    distance is below r), ``min_distance`` and ``tracking_error`` [m], ``wheel_torques`` and
    ``requested_torques`` [N m], ``saturated``, ``contact``, ``overspeed``, ``out_of_arena``,
    ``shield_active``, ``shield_u_nominal`` and ``shield_u`` [m/s^2], ``shield_intervention``
    ‖u − u^o‖ [m/s^2], ``shield_nearest_estimate`` [m] (inf when nothing is sensed),
    ``shield_<name>`` for each diagnostic of the filter and ``reward_<term>`` for each reward
    term."""
    return {"time": np.broadcast_to(np.asarray(world.t, dtype=float)[:, None],
                                    (world.B, world.N)),
            "cost": out["cost"].astype(float), "min_distance": out["min_distance"],
            "tracking_error": out["tracking_error"], "wheel_torques": out["torques"],
            "requested_torques": out["requested_torques"], "saturated": out["saturated"],
            "contact": out["contact"], "overspeed": out["overspeed"],
            "out_of_arena": out["out_of_arena"],
            **shield_arrays(out["u"], out["u_nominal"], out["shield_active"],
                            out["shield_diagnostics"], out["nearest_estimate"]),
            **{f"reward_{k}": np.asarray(v) for k, v in terms.items()}}


def nest_info(info: dict) -> dict:
    """The nested form of one vehicle's flat info: the ``shield_`` keys in ``info["shield"]``
    and the ``reward_`` keys in ``info["reward_terms"]`` (see :data:`NESTED`)."""
    nested: dict = StepInfo({name: StepInfo() for name in NESTED.values()})
    for key, value in info.items():
        prefix, _, rest = key.partition("_")
        if prefix in NESTED:
            nested[NESTED[prefix]][rest] = value
        else:
            nested[key] = value
    return nested


def step_infos(world: World, out: dict[str, np.ndarray], terms: dict[str, np.ndarray],
               b: int, vehicles=None, info_format: str = "flat") -> list[dict]:
    """The info dicts (see :func:`vehicle_rows` for the types) of ``vehicles``
    (default all) in world ``b``: the keys of :func:`info_arrays`, nested when
    ``info_format="nested"``."""
    idx = range(world.N) if vehicles is None else vehicles
    infos = vehicle_rows(info_arrays(world, out, terms), b, idx)
    return infos if info_format == "flat" else [nest_info(info) for info in infos]


def env_step(world: World, action: np.ndarray, rng, flags: StepFlags, vehicles,
             info_format: str = "flat", layout=None):
    """One step of world 0 for an env: the rewards (the sum of the reward terms, Python
    floats), the termination flags (:func:`terminal_flags`) and the infos (:func:`step_infos`)
    of ``vehicles``, and the ``(B, N, D)`` observations of ``layout`` (an
    :class:`~unicycle_env.observations.ObservationLayout` of ``world``) after
    :meth:`World.step` of ``action`` ``(1, N, 2)`` (finite; clipped by the world) with the
    switches ``flags`` (:meth:`World.step_flags`).

    When the compiled step runs (:meth:`World.step_columns` is not None) the values are read
    from the kernel's columns (:func:`column_infos`) without building the step's dict, and
    the observations come from the same compiled call when ``layout.compiled()``; otherwise
    from :meth:`World.step`'s output and ``layout.build()``, the specification (tests check
    that both give the same values, types and keys)."""
    cols = world.step_columns(action, rng, flags, layout)
    if cols is not None:
        out_f, out_b, obs = cols
        terms, flags_ = out_f[0, :, F_REWARD:F_REWARD + 4].tolist(), out_b[0].tolist()
        # the terms in REWARD_TERMS' order, summed as sum() does (the same rounding)
        rewards = [0 + terms[i][0] + terms[i][1] + terms[i][2] + terms[i][3] for i in vehicles]
        terminated = [flags_[i][B_CONTACT] or flags_[i][B_ARENA] or flags_[i][B_SPEED]
                      for i in vehicles]
        infos = column_infos(world, out_f, out_b, 0, vehicles, info_format)
    else:
        torque, shielded, background = flags.given
        out = world.step(action, rng, torque=torque, shielded=shielded, background=background)
        terms = world.rewards(out)
        total = sum(terms.values())[0]
        done = terminal_flags(out)[0]
        rewards = [float(total[i]) for i in vehicles]
        terminated = [bool(done[i]) for i in vehicles]
        infos = step_infos(world, out, terms, 0, vehicles, info_format)
        obs = None
    if obs is None and layout is not None:
        obs = layout.build()
    return rewards, terminated, infos, obs


def remembered_flags(cache: dict, world: World, key, torque=None, shielded=None,
                     background=None) -> StepFlags:
    """:meth:`World.step_flags` of the switches, kept in the env's ``cache`` under ``key`` (the
    caller's quick description of their values, so that a mask reassigned or edited in place
    gets its own) and remade when the world's filter has changed; a few at a time."""
    flags = cache.get(key)
    if flags is None or flags.filter is not world.filter:
        if len(cache) > 8:
            cache.clear()
        flags = cache[key] = world.step_flags(torque=torque, shielded=shielded,
                                              background=background)
    return flags


def step_output(world: World, action: np.ndarray, rng, flags: StepFlags) -> dict:
    """:meth:`World.step`'s output for the switches ``flags`` (:meth:`World.step_flags`) and
    checked, finite float64 ``action`` ``(B, N, 2)``: from the compiled kernel's columns
    without the step's checks when :meth:`World.columns_ok`, else from :meth:`World.step`."""
    cols = world.step_columns(action, rng, flags)
    if cols is not None:
        return _accel.unpack(world, *cols[:2])
    torque, shielded, background = flags.given
    return world.step(action, rng, torque=torque, shielded=shielded, background=background)


_F64 = np.float64


def column_infos(world: World, out_f: np.ndarray, out_b: np.ndarray, b: int, vehicles,
                 info_format: str = "flat") -> list[dict]:
    """:func:`step_infos` read from the compiled step's columns (:meth:`World.step_columns`:
    fresh arrays, so the infos' arrays are views that nothing else writes): the same keys in
    the same order, the same types and values."""
    t = world.t[b]
    f = world.filter
    diag = world.__dict__.get("_info_diag")
    if diag is None or diag[0] is not f or diag[1] is not f.diagnostics:
        diag = world.__dict__["_info_diag"] = (f, f.diagnostics, tuple(
            (f"shield_{name}", *_accel.DIAGNOSTIC_COLUMNS[name]) for name in f.diagnostics))
    infos = []
    for i in vehicles:
        fr, br = out_f[b, i], out_b[b, i]
        info = StepInfo({"time": t, "cost": _F64(br[B_COST]), "min_distance": fr[F_DMIN],
                "tracking_error": fr[F_TRACK], "wheel_torques": fr[F_TQ:F_TQ + 2],
                "requested_torques": fr[F_REQ:F_REQ + 2], "saturated": br[B_SAT, ...],
                "contact": br[B_CONTACT, ...], "overspeed": br[B_SPEED, ...],
                "out_of_arena": br[B_ARENA, ...], "shield_active": br[B_ACTIVE, ...],
                "shield_u_nominal": fr[F_UNOM:F_UNOM + 2], "shield_u": fr[F_U:F_U + 2],
                "shield_intervention": fr[F_INTERV], "shield_nearest_estimate": fr[F_NEAR]})
        for key, col, positive in diag[2]:
            info[key] = _F64(fr[col] > 0) if positive else fr[col]
        info["reward_tracking"], info["reward_effort"] = fr[F_REWARD], fr[F_REWARD + 1]
        info["reward_safety"], info["reward_contact"] = fr[F_REWARD + 2], fr[F_REWARD + 3]
        infos.append(info)
    return infos if info_format == "flat" else [nest_info(info) for info in infos]


def reset_infos(world: World, b: int, vehicles=None, info_format: str = "flat") -> list[dict]:
    """The infos at reset: the keys of :func:`step_infos` with the measurements of the start
    state, no input, nothing active and every reward term 0."""
    out = world.idle_output()
    return step_infos(world, out, out["reward_terms"], b, vehicles, info_format)


def shield_arrays(u, u_nominal, active, diagnostics, nearest) -> dict[str, np.ndarray]:
    """The ``shield_`` keys of :func:`info_arrays` from the inputs u and u^o ``(..., 2)``
    [m/s^2], the ``(...)`` flags, the filter's named ``(...)`` diagnostics (such as ``V``, the
    paper's law's largest avoidance value (17) [m^2/s^2]) and the nearest estimated distances
    [m]."""
    return {"shield_active": np.asarray(active), "shield_u_nominal": u_nominal, "shield_u": u,
            "shield_intervention": intervention_terms(u[..., 0] - u_nominal[..., 0],
                                                      u[..., 1] - u_nominal[..., 1]),
            "shield_nearest_estimate": np.asarray(nearest),
            **{f"shield_{k}": np.asarray(v) for k, v in diagnostics.items()}}


def vehicle_rows(arrays: dict[str, np.ndarray], b: int, vehicles) -> list[dict]:
    """Per-vehicle :class:`StepInfo` dicts of ``(B, N)``/``(B, N, 2)`` arrays in world ``b``:
    numbers as ``np.float64`` scalars, flags as 0-d numpy bool arrays, numpy copies for the
    2-vectors.

    Both kinds have a ``dtype`` (TorchRL's info readers need one) and are batched into numeric
    arrays by Gymnasium's vector envs (which turn ``np.bool_`` scalars into object arrays)."""
    rows = {k: v[b] for k, v in arrays.items()}
    return [StepInfo({k: (v[i].copy() if v.ndim == 2 else
                          np.array(v[i]) if v.dtype == bool else v[i]) for k, v in rows.items()})
            for i in vehicles]


def put_shield_info(info: dict, shield: dict) -> None:
    """Write one vehicle's ``shield_`` keys (a row of :func:`shield_arrays`) into ``info``, in
    the format ``info`` has (nested when it holds a ``shield`` dict)."""
    if isinstance(info.get("shield"), dict):
        info["shield"] = nest_info(shield)["shield"]
    else:
        info.update(shield)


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

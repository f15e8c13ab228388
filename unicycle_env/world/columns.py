"""The step's output: one pair of arrays with named columns, and every view of it.

Every stage of :meth:`World.step <unicycle_env.world.World.step>` writes its results into two
fresh arrays per step, ``f`` ``(B, N, F)`` float64 and ``b`` ``(B, N, N_BOOL)`` bool, whose columns
are named here (:data:`FLOAT_COLUMNS`, :data:`BOOL_COLUMNS`, then one float column per
diagnostic the world's safety filter declares). Both backends write the same columns. The
step's dict-like :class:`StepOutput`, the envs' flat and nested per-vehicle infos
(:func:`vehicle_infos`) and the vector env's per-key arrays (:func:`info_arrays`) are views of
them; nothing else builds an info.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Iterator, Mapping
from typing import Any, Literal, overload

import numpy as np

from ..rewards import REWARD_TERMS

__all__ = ["FLOAT_COLUMNS", "BOOL_COLUMNS", "N_FLOAT", "N_BOOL", "StepOutput", "StepInfo",
           "INFO_FORMATS", "NESTED", "check_info_format", "nest_info", "vehicle_infos",
           "info_arrays", "info_keys", "vehicle_steps"]

FLOAT_COLUMNS = (("u_nominal", 2), ("u_filtered", 2), ("z", 2), ("z_dot", 2),
                 ("nearest_estimate", 1), ("action", 2), ("u", 2), ("requested_torques", 2),
                 ("torques", 2), ("min_distance", 1), ("margin", 1), ("tracking_error", 1),
                 ("reward_tracking", 1), ("reward_effort", 1), ("reward_safety", 1),
                 ("reward_contact", 1), ("reward", 1), ("intervention", 1))
"""The float columns per vehicle, ``(name, width)`` in order:

* ``u_nominal`` [m/s^2]: u^o, the linearised input (6) the action asks for (the law (10) of a
  scripted vehicle), before the filter; ``u_filtered``: the filter's output (u^o projected onto
  ‖u‖ <= mu_bar where it did not act); ``z``, ``z_dot`` [m, m/s]: the front point (4) and its
  velocity at the step's start (what the filter sees); ``nearest_estimate`` [m]: the nearest
  estimated distance ‖z − ẑ_e‖ over sensed entities (inf: none);
* ``action``: the applied action in ``[-1, 1]²``; ``u`` [m/s^2]: the input it realises;
  ``requested_torques`` [N m]: what the action, or the filter on a torque action, asked for
  (beyond ±M when ``saturated``); ``torques`` [N m]: applied, within ±M;
* ``min_distance`` [m]: min over entities of the true ‖z_i − z_e^c‖ after the step;
  ``margin`` [m]: min of ‖z_i − z_e^c‖ − r_ie; ``tracking_error`` [m]: ‖z − z^d‖;
* ``reward_<term>``: the reward terms (:data:`~unicycle_env.rewards.REWARD_TERMS`);
  ``reward``: their sum, in that order; ``intervention`` [m/s^2]: ‖u − u^o‖
  (:func:`unicycle_env.safety.base.intervention_terms`).

The filter's declared diagnostics follow from column :data:`N_FLOAT` on, in declared order."""
BOOL_COLUMNS = (("shield_active", 1), ("saturated", 1), ("cost", 1), ("contact", 1),
                ("out_of_arena", 1), ("overspeed", 1), ("uncertified", 1), ("terminated", 1))
"""The boolean columns per vehicle: the filter acted; a requested torque exceeded ±M; a true
distance is inside r (the safety cost); bodies touch; the front point left the arena; a speed
exceeded twice Lemma 2.1's bound (:data:`unicycle_env.world.SPEED_LIMIT_FACTOR`); the period
is outside what the vehicle's certificate covers (:mod:`unicycle_env.safety.neighbours`: the
estimates the law used this period, in the command stage); the episode ends here (contact,
out of arena or over-speed: the one termination test, in the sense stage)."""


def _offsets(columns: Iterable[tuple[str, int]]) -> dict[str, int]:
    out, at = {}, 0
    for name, width in columns:
        out[name] = at
        at += width
    return out


_FO, _BO = _offsets(FLOAT_COLUMNS), _offsets(BOOL_COLUMNS)
N_FLOAT = sum(w for _, w in FLOAT_COLUMNS)
N_BOOL = sum(w for _, w in BOOL_COLUMNS)
# Column indices as module constants: numba freezes globals into the compiled stages.
F_UNOM, F_UFILT, F_Z, F_ZDOT, F_NEAR = (_FO[k] for k in (
    "u_nominal", "u_filtered", "z", "z_dot", "nearest_estimate"))
F_ACT, F_U, F_REQ, F_TQ = (_FO[k] for k in ("action", "u", "requested_torques", "torques"))
F_DMIN, F_MARGIN, F_TRACK = (_FO[k] for k in ("min_distance", "margin", "tracking_error"))
F_REWARD = _FO["reward_tracking"]  # the four reward terms follow in REWARD_TERMS' order
F_RSUM, F_INTERV = _FO["reward"], _FO["intervention"]
F_DIAG = N_FLOAT  # the filter's diagnostics
B_ACTIVE, B_SAT, B_COST, B_CONTACT, B_ARENA, B_SPEED, B_UNCERT, B_TERM = (
    _BO[k] for k, _ in BOOL_COLUMNS)

_WIDTH = dict(FLOAT_COLUMNS)
_FLOAT_VIEW = {k: (slice(i, i + 2) if _WIDTH[k] == 2 else i) for k, i in _FO.items()}
_BOOL_VIEW = dict(_BO)
_OUTPUT_KEYS = ("u_nominal", "nearest_estimate", "action", "u", "requested_torques", "torques",
                "min_distance", "margin", "tracking_error", "intervention", "shield_active",
                "saturated", "cost", "contact", "out_of_arena", "overspeed", "uncertified",
                "terminated",
                "reward", "reward_terms", "shield_diagnostics")


class StepOutput(Mapping[str, "np.ndarray | dict[str, np.ndarray]"]):
    """What one step of B worlds gives, per vehicle: a read-only mapping of named views of the
    step's columns (``out["contact"]`` is ``(B, N)`` bools, ``out["torques"]`` ``(B, N, 2)``
    [N m], ``out["reward_terms"]`` and ``out["shield_diagnostics"]`` dicts of ``(B, N)``
    arrays; the keys are the columns of :data:`FLOAT_COLUMNS` and :data:`BOOL_COLUMNS` that a
    caller reads, see the module docstring for their units).

    Attributes:
        f: ``(B, N, N_FLOAT + D)`` the float columns, D the filter's diagnostics.
        b: ``(B, N, N_BOOL)`` the boolean columns.
        diagnostics: the filter's diagnostic names (columns ``N_FLOAT …``).
        t: ``(B,)`` the worlds' time after the step [s] (a copy).
        obs: ``(B, N, D)`` float32 observations of the new state when the step was given a
            layout, else None.
    """

    __slots__ = ("f", "b", "diagnostics", "t", "obs")

    def __init__(self, f: np.ndarray, b: np.ndarray, diagnostics: tuple[str, ...],
                 t: np.ndarray, obs: np.ndarray | None = None) -> None:
        self.f, self.b, self.diagnostics, self.t, self.obs = f, b, diagnostics, t, obs

    @overload  # (the two named keys give dicts of arrays, every other key an array)
    def __getitem__(  # type: ignore[overload-overlap]
            self, key: Literal["reward_terms", "shield_diagnostics"]) -> dict[str, np.ndarray]: ...

    @overload
    def __getitem__(self, key: str) -> np.ndarray: ...

    def __getitem__(self, key: str) -> np.ndarray | dict[str, np.ndarray]:
        col = _FLOAT_VIEW.get(key)
        if col is not None:
            return self.f[:, :, col]
        col = _BOOL_VIEW.get(key)
        if col is not None:
            return self.b[:, :, col]
        if key == "reward_terms":
            return {name: self.f[:, :, F_REWARD + j] for j, name in enumerate(REWARD_TERMS)}
        if key == "shield_diagnostics":
            return {name: self.f[:, :, F_DIAG + j] for j, name in enumerate(self.diagnostics)}
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        return iter(_OUTPUT_KEYS)

    def __len__(self) -> int:
        return len(_OUTPUT_KEYS)

    @property
    def terminated(self) -> np.ndarray:
        """``(B, N)`` the vehicles whose episode ends here: contact, leaving the arena or
        over-speed (the one termination test of every env, made by the sense stage)."""
        return self.b[:, :, B_TERM]

    @property
    def reward(self) -> np.ndarray:
        """``(B, N)`` the reward: the sum of the reward terms, in their order."""
        return self.f[:, :, F_RSUM]


def vehicle_steps(out: StepOutput, b: int,
                  vehicles: Iterable[int]) -> tuple[list[float], list[bool]]:
    """The rewards (Python floats, :attr:`StepOutput.reward`) and terminations (Python bools,
    :attr:`StepOutput.terminated`) of ``vehicles`` in world ``b``, read row by row (what the
    single and multi env return)."""
    f, e = out.f, out.b
    return ([f.item(b, i, F_RSUM) for i in vehicles],
            [e.item(b, i, B_TERM) for i in vehicles])


# --- infos ------------------------------------------------------------------------------------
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

    def __deepcopy__(self, memo: dict[int, Any]) -> StepInfo:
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


def check_info_format(value: object) -> str:
    """``value`` if it is one of :data:`INFO_FORMATS`, else ``ValueError`` naming them."""
    if not isinstance(value, str) or value not in INFO_FORMATS:
        raise ValueError(f"info_format must be one of {INFO_FORMATS}, got {value!r}")
    return value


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


_F64 = np.float64


def vehicle_infos(out: StepOutput, b: int, vehicles: Iterable[int],
                  info_format: str = "flat") -> list[dict]:
    """The info dicts of ``vehicles`` in world ``b``: views of one step's columns (fresh
    arrays per step, so nothing else writes them).

    Keys, in this order (see the Info section of
    :class:`~unicycle_env.envs.single.TrackingEnv`): ``time`` [s], ``cost`` (1.0 while a true
    distance is inside r), ``min_distance``, ``tracking_error`` [m], ``wheel_torques``,
    ``requested_torques`` [N m], ``saturated``, ``contact``, ``overspeed``, ``out_of_arena``,
    ``uncertified`` (the period was outside the certificate), ``shield_active``,
    ``shield_u_nominal``, ``shield_u``, ``shield_intervention`` [m/s^2],
    ``shield_nearest_estimate`` [m], ``shield_<name>`` per diagnostic of the filter, and
    ``reward_<term>`` per reward term. Numbers are ``np.float64``, flags 0-d bool arrays,
    2-vectors arrays; ``info_format="nested"`` groups them (:func:`nest_info`)."""
    t = out.t[b]
    f, bo = out.f[b], out.b[b]
    cost = bo[:, B_COST].tolist()  # Python bools (a numpy bool is a slow dict key)
    diags = _diag_keys(out.diagnostics)
    infos: list[dict] = []
    for i in vehicles:
        fr, br = f[i], bo[i]  # (one index per number: quicker than iterating the row)
        info = StepInfo(
            time=t, cost=_COST[cost[i]], min_distance=fr[F_DMIN],
            tracking_error=fr[F_TRACK], wheel_torques=fr[F_TQ:F_TQ + 2],
            requested_torques=fr[F_REQ:F_REQ + 2], saturated=br[B_SAT, ...],
            contact=br[B_CONTACT, ...], overspeed=br[B_SPEED, ...],
            out_of_arena=br[B_ARENA, ...], uncertified=br[B_UNCERT, ...],
            shield_active=br[B_ACTIVE, ...],
            shield_u_nominal=fr[F_UNOM:F_UNOM + 2], shield_u=fr[F_U:F_U + 2],
            shield_intervention=fr[F_INTERV], shield_nearest_estimate=fr[F_NEAR])
        for key, col in diags:
            info[key] = fr[col]
        info["reward_tracking"] = fr[F_REWARD]
        info["reward_effort"] = fr[F_REWARD + 1]
        info["reward_safety"] = fr[F_REWARD + 2]
        info["reward_contact"] = fr[F_REWARD + 3]
        infos.append(info)
    return infos if info_format == "flat" else [nest_info(info) for info in infos]


_COST = (_F64(0.0), _F64(1.0))  # the cost flag as the float64 info value
_DIAG_KEYS: dict = {}


def _diag_keys(diagnostics: tuple[str, ...]) -> tuple:
    """``(info key, column)`` of a filter's diagnostics (made once per tuple of names)."""
    keys = _DIAG_KEYS.get(diagnostics)
    if keys is None:
        if len(_DIAG_KEYS) > 64:
            _DIAG_KEYS.clear()
        keys = _DIAG_KEYS[diagnostics] = tuple(
            (f"shield_{name}", F_DIAG + j) for j, name in enumerate(diagnostics))
    return keys


def info_keys(diagnostics: tuple[str, ...]) -> tuple[str, ...]:
    """The flat info keys, in order, for a filter with these diagnostics."""
    return (("time", "cost", "min_distance", "tracking_error", "wheel_torques",
             "requested_torques", "saturated", "contact", "overspeed", "out_of_arena",
             "uncertified", "shield_active", "shield_u_nominal", "shield_u", "shield_intervention",
             "shield_nearest_estimate") + tuple(f"shield_{d}" for d in diagnostics)
            + tuple(f"reward_{k}" for k in REWARD_TERMS))


_ARRAY_OF: dict[str, tuple[int | slice, bool]] = {
    "cost": (B_COST, True), "min_distance": (F_DMIN, False),
    "tracking_error": (F_TRACK, False), "wheel_torques": (slice(F_TQ, F_TQ + 2), False),
    "requested_torques": (slice(F_REQ, F_REQ + 2), False),
    "saturated": (B_SAT, True), "contact": (B_CONTACT, True),
    "overspeed": (B_SPEED, True), "out_of_arena": (B_ARENA, True),
    "uncertified": (B_UNCERT, True),
    "shield_active": (B_ACTIVE, True),
    "shield_u_nominal": (slice(F_UNOM, F_UNOM + 2), False),
    "shield_u": (slice(F_U, F_U + 2), False), "shield_intervention": (F_INTERV, False),
    "shield_nearest_estimate": (F_NEAR, False),
    **{f"reward_{k}": (F_REWARD + j, False) for j, k in enumerate(REWARD_TERMS)}}


def info_arrays(out: StepOutput, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """The flat infos of every vehicle of every world as arrays: ``(B, N)``, ``(B, N, 2)`` for
    the 2-vectors (``cost`` as floats, the flags as bools): the keys of :func:`info_keys`
    (only ``keys`` when given), views of the step's columns."""
    B, N = out.f.shape[:2]
    diags = {f"shield_{d}": F_DIAG + j for j, d in enumerate(out.diagnostics)}
    res = {}
    for key in info_keys(out.diagnostics) if keys is None else keys:
        if key == "time":
            res[key] = np.broadcast_to(np.asarray(out.t, dtype=float)[:, None], (B, N))
        elif key in diags:
            res[key] = out.f[:, :, diags[key]]
        else:
            col, flag = _ARRAY_OF[key]
            res[key] = (out.b[:, :, col].astype(float) if key == "cost"
                        else out.b[:, :, col] if flag else out.f[:, :, col])
    return res

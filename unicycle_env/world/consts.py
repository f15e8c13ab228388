"""The arrays every stage reads: the world's state, one step's control, the packed constants.

The stages of :mod:`.stages` (numpy) and :mod:`.kernels` (compiled) take the same arguments:
plain tuples of arrays in the field order of :class:`StepState` and :class:`StepControl`, and
the world's constants packed into three flat arrays (:func:`pack_consts`; each array argument
costs a compiled call about 0.1 µs, so 29 tables travel as 3), which :func:`unpack_consts`
takes apart into the named views of :class:`StepConsts` (in numpy and inside the kernels
alike).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["OBS_FIELDS", "OBS_NEIGHBOUR_FIELDS", "OBS", "StepState", "StepControl",
           "StepConsts", "StepDraws", "VP_COLUMNS", "SENS_COLUMNS", "RULE_IDS", "RULE_MOST_URGENT",
           "FILTER_IDS",
           "pack_consts", "unpack_consts", "STAGES", "SEARCHES", "S_COMMAND", "S_FILTER",
           "S_ACTUATE", "S_SEARCH", "S_SENSE", "S_OBSERVE", "GRID_CELLS_PER_ENTITY",
           "GRID_MIN_ENTITIES"]

STAGES = ("command", "filter", "actuate", "search", "sense", "observe")
"""The stages of one control period, in order (their numbers are the indices here):

0. ``command``: the action in ``[-1, 1]²`` (law (10) for the scripted vehicles), the input u^o
   it asks for, the front point and its velocity, the nearest estimate;
1. ``filter``: the safety filter on u^o (compiled for the built-in filters, else the filter's
   own Python, between two compiled calls);
2. ``actuate``: the filtered input back to an action, the wheel torques (5)/(2), saturation at
   ±M, RK4 of (1) under the torque hold, the time, the entities' centres into the delay buffer;
3. ``search``: the neighbour search on a uniform grid of the entities' centres (cell lists,
   O(N + E) per world): every vehicle's new sensed set (the gate on the delayed centres, in
   entity order, into the slots of ``next``) and the true-distance measurements (nearest
   entity, margin to r, the cost and contact flags);
4. ``sense``: the sensing noise (its draws: counter-based in the stage, or given by a Python
   noise between two compiled calls), delayed noisy quantised estimates with dropouts, merged
   with the held tracks, the tracking error, the reward terms and the termination flags;
5. ``observe``: the observation rows of :class:`~unicycle_env.world.observations.ObservationLayout`.
"""

S_COMMAND, S_FILTER, S_ACTUATE, S_SEARCH, S_SENSE, S_OBSERVE = range(len(STAGES))
"""The stages' numbers (what the runs ``first … last`` take)."""

GRID_MIN_ENTITIES = 16
"""The compiled search puts a world of at most this many entities in one cell (every entity
against every vehicle, without the delayed centres' shifts that size a grid's cells), where
that is quicker; its sets and measurements are the grid's bit for bit either way."""

GRID_CELLS_PER_ENTITY = 2
"""The search grid's cells per entity, at most (its cell is the larger of the largest search
radius and the side that keeps the cells below ``2·E``): O(N + E) memory and work per world."""

SEARCHES = {"all-pairs": 0, "grid": 1}
"""The neighbour searches of the search stage: every entity against every vehicle (the
reference), or the uniform grid (the default). Both give the same sets and measurements bit
for bit (tested)."""


OBS_FIELDS = ("err_x", "err_y", "ref_vx", "ref_vy", "ref_ax", "ref_ay", "vel_x", "vel_y",
              "cos_phi", "sin_phi", "v", "omega", "k", "mu_bar", "G", "kappa")
"""The base entries of an observation row, in order (table and units:
:mod:`unicycle_env.world.observations`); the neighbour slots follow."""
OBS_NEIGHBOUR_FIELDS = ("nb_dx", "nb_dy", "nb_present", "nb_moving")
"""The entries of each neighbour slot, in order."""
(O_ERR, O_REF_V, O_REF_A, O_VEL, O_COS, O_SIN, O_V, O_OMEGA, O_K, O_MU, O_G, O_KAPPA,
 O_NB) = (0, 2, 4, 6, 8, 9, 10, 11, 12, 13, 14, 15, len(OBS_FIELDS))
OBS = {"err": O_ERR, "ref_v": O_REF_V, "ref_a": O_REF_A, "vel": O_VEL, "cos_phi": O_COS,
       "sin_phi": O_SIN, "v": O_V, "omega": O_OMEGA, "k": O_K, "mu_bar": O_MU, "G": O_G,
       "kappa": O_KAPPA, "neighbours": O_NB}
"""Where each entry of an observation row starts (a 2-vector takes two entries): the one place
the observation stages and the agents that read rows (:mod:`unicycle_env.agents.tracking`,
:mod:`unicycle_env.agents.resolve`) take their indices from (``O_*``, the same as ints)."""


class StepState(NamedTuple):
    """The world's arrays the stages read and update in place (persistent: never rebound,
    except the neighbour slots, reallocated when a vehicle senses more than their capacity C).

    Each vehicle holds its tracks in C *slots*: slots ``0 … n−1`` hold the n entities it senses,
    in increasing entity index, the others ``−1``."""

    state: np.ndarray     # (B, N, 5) [x, y, φ, v, ω]
    t: np.ndarray         # (B,) time [s]
    tick: np.ndarray      # (B,) int64 control periods since the reset (the draws' counter)
    key: np.ndarray       # (B,) uint64 the world's noise key (drawn at the reset)
    ref: np.ndarray       # (B, N, 4, 2) Lissajous parameters of the references
    obst: np.ndarray      # (B, M, 2) obstacle centres [m]
    mover: np.ndarray     # (B, P, 4, 2) Lissajous parameters of the movers
    hist: np.ndarray      # (B, H, E, 2) past entity centres [m] (ring buffer)
    nb: np.ndarray        # (B, N, C) int64 the entity of each slot (−1: empty)
    est: np.ndarray       # (B, N, C, 2) estimates ẑ_e [m]
    drops: np.ndarray     # (B, N, C) int64 consecutive lost samples
    sensed: np.ndarray    # (B, N, C) the slot holds a sensed entity (nb >= 0)
    next: np.ndarray      # (B, N, C) int64 the search stage's new sets (the sense stage's input)
    over: np.ndarray      # (B,) int64 the search's largest set where it exceeds C, else 0


class StepControl(NamedTuple):
    """What one step is asked to do."""

    action: np.ndarray      # (B, N, 2) float64 (clipped to [-1, 1] by the command stage)
    torque: np.ndarray      # (N,) wheel-torque actions
    on: np.ndarray          # (1, N) or (B, N) the vehicles whose filter is on
    background: np.ndarray  # (N,) vehicles on law (10)
    any_on: bool            # some filter is on
    ptr: int                # the history's current slot
    rewards: bool           # compute the reward terms (False at a reset)


class StepDraws(NamedTuple):
    """The random numbers of one sensing update, per slot of the search's new sets
    (:mod:`.noise`): arrays ``(n, N, C)`` given by a Python noise (empty for a source that is
    off), or, with ``counter`` True, none: the sense stage draws them itself
    (:func:`unicycle_env.sensing.counter_uniform_terms`)."""

    u: np.ndarray       # (n, N, C) disc noise: radius draws in [0, 1] (the radius is √u·r)
    turn: np.ndarray    # (n, N, C) disc noise: angle draws in [0, 1] (the angle −π + 2π·turn)
    gauss: np.ndarray   # (n, N, C, 2) standard normal pairs
    drop: np.ndarray    # (n, N, C) dropout draws in [0, 1)
    counter: bool = False  # the built-in counter-based draws, made in the stage


class StepConsts(NamedTuple):
    """Per-vehicle, per-kind and per-entity constants (:func:`unpack_consts` of the packed
    arrays). The design tables are per vehicle and entity kind (0 static, 1 moving: the
    column ``int(moving[e])``)."""

    vp: np.ndarray         # (N, 13) vehicle parameters, columns VP_COLUMNS
    sens: np.ndarray       # (N, 7) sensing, columns SENS_COLUMNS
    lag_lo: np.ndarray     # (N,) whole control periods of the delay
    lag_frac: np.ndarray   # (N,) fraction of a period of the delay
    max_drops: np.ndarray  # (N,) longest dropout hold [periods]
    lag_group: np.ndarray  # (N,) the vehicle's delay among the distinct delays
    lag_rep: np.ndarray    # (G,) a vehicle of each distinct delay
    gain_r: np.ndarray     # (N, 2) design r [m]
    gain_R: np.ndarray     # (N, 2) design R [m]
    gain_h: np.ndarray     # (N, 2) design h [m]
    gain_K: np.ndarray     # (N, 2) design K_a [m^4/s^2]
    diam: np.ndarray       # (E,) body diameters [m]
    rule: int              # RULE_IDS
    dt: float              # control period [s]
    substeps: int          # RK4 steps per period
    arena: float           # half-width of the arena [m]
    weights: np.ndarray    # (4,) reward weights, in REWARD_TERMS' order
    eta: np.ndarray        # (E,) entity speed bounds [m/s]
    moving: np.ndarray     # (E,) 1.0 for vehicles and movers
    cooperative: np.ndarray  # (E,) the vehicles
    covered: np.ndarray    # (N, 2) bool the vehicle's design against the kind is certified
    conflict: np.ndarray   # (N, 2) design conflict radius r̄ [m]
    coop: np.ndarray       # (N,) bool the design against moving entities is cooperative (4.2)
    assumed: np.ndarray    # (N,) the speed bound η_j^c [m/s] the moving design assumes
    reach: np.ndarray      # (N,) contact reach L_i + (d_i + max d_e)/2 from z_i [m]
    search: int            # SEARCHES


VP_COLUMNS = ("rho", "m", "l", "J", "M", "k", "L", "mu_bar", "G", "kappa", "d", "v_limit",
              "omega_limit")
"""Columns of :attr:`StepConsts.vp` (``v_limit``, ``omega_limit``: the over-speed limits)."""
(VP_RHO, VP_M, VP_L_AXLE, VP_J, VP_TORQUE, VP_K, VP_L, VP_MU, VP_G, VP_KAPPA, VP_D, VP_VLIM,
 VP_WLIM) = range(len(VP_COLUMNS))
SENS_COLUMNS = ("noise_radius", "noise_std", "noise_clip", "quantization", "dropout", "R",
                "sample_steps")
"""Columns of :attr:`StepConsts.sens` (R: the detection radius [m]; sample_steps: the control
periods between two refreshes of an estimate, ``World.sample_steps``)."""
N_VP, N_SENS = len(VP_COLUMNS), len(SENS_COLUMNS)

RULE_IDS = {"saturated_sum": 0, "most_urgent": 1, "normalised_sum": 2}
"""The composition rules (:data:`unicycle_env.safety.avoidance.RULES`) as the stages number them."""
RULE_MOST_URGENT = RULE_IDS["most_urgent"]
"""The rule whose composed input ignores entities outside their inner radius h (the others'
reach is R: :func:`unicycle_env.safety.neighbours.rule_reach`)."""
FILTER_IDS = {"avoidance": 0, "cbf-qp": 1}
"""The built-in filters the compiled filter stage implements
(:meth:`unicycle_env.safety.base.SafetyFilter.compiled`)."""

_CONST_FLOATS = ("vp", "sens", "lag_frac", "gain_r", "gain_R", "gain_h", "gain_K", "diam",
                 "weights", "eta", "moving", "reach", "conflict", "assumed")
_CONST_INTS = ("lag_lo", "max_drops", "lag_group", "lag_rep")
_CONST_BOOLS = ("cooperative", "covered", "coop")


def pack_consts(c: StepConsts) -> tuple:
    """``c`` as the stages take it: its arrays flattened into one float, one int and one bool
    array in :class:`StepConsts`' field order, then ``rule, dt, substeps, arena, search``."""

    def flat(names: tuple[str, ...], dtype: type) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate(
            [np.ravel(getattr(c, k)).astype(dtype) for k in names]))

    return (flat(_CONST_FLOATS, np.float64), flat(_CONST_INTS, np.int64),
            flat(_CONST_BOOLS, np.bool_), int(c.rule), float(c.dt), int(c.substeps),
            float(c.arena), int(c.search))


def unpack_consts(c: tuple, N: int, E: int) -> tuple:
    """The :class:`StepConsts` fields (views, as a plain tuple) of :func:`pack_consts`' arrays
    for N vehicles and E entities (compiled into the kernels too)."""
    cf, ci, cb, rule, dt, substeps, arena, search = c
    o = 0
    vp = cf[o:o + N * N_VP].reshape((N, N_VP))
    o += N * N_VP
    sens = cf[o:o + N * N_SENS].reshape((N, N_SENS))
    o += N * N_SENS
    lag_frac = cf[o:o + N]
    o += N
    gr = cf[o:o + N * 2].reshape((N, 2))
    gR = cf[o + N * 2:o + 4 * N].reshape((N, 2))
    gh = cf[o + 4 * N:o + 6 * N].reshape((N, 2))
    gK = cf[o + 6 * N:o + 8 * N].reshape((N, 2))
    o += 8 * N
    diam = cf[o:o + E]
    weights = cf[o + E:o + E + 4]
    eta = cf[o + E + 4:o + 2 * E + 4]
    moving = cf[o + 2 * E + 4:o + 3 * E + 4]
    reach = cf[o + 3 * E + 4:o + 3 * E + 4 + N]
    conflict = cf[o + 3 * E + 4 + N:o + 3 * E + 4 + 3 * N].reshape((N, 2))
    assumed = cf[o + 3 * E + 4 + 3 * N:o + 3 * E + 4 + 4 * N]
    return (vp, sens, ci[0:N], lag_frac, ci[N:2 * N], ci[2 * N:3 * N], ci[3 * N:], gr, gR, gh,
            gK, diam, rule, dt, substeps, arena, weights, eta, moving, cb[0:E],
            cb[E:E + 2 * N].reshape((N, 2)), conflict, cb[E + 2 * N:E + 3 * N], assumed, reach,
            search)

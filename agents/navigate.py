"""Navigation on the static map, above the shield: a shortest-path field per vehicle.

The detour rule (:mod:`.resolve`) sees only what a vehicle senses within R = 0.75 m, so among
the discs of ``goals`` it learns a cluster's extent by following it, and a wrong side or a
concave cluster costs loops that outlast the horizon (the docs' liveness page). Without the
discs the same vehicles arrive: ``goals`` N = 32 with ``obstacle_share=0`` reached 100 % of
512 vehicles (16 episodes), against 97.9 % with them. The static discs are a map: they do not
move, and a planner that knows them (as a robot knows its building) removes that failure.

The rule ``"navigate"`` of :class:`~.resolve.ResolvingPolicy` is the detour rule toward a
*carrot* instead of the reference itself:

1. **The field** (:func:`plan_fields`, once per episode, from :class:`StaticMap`): per
   vehicle, a shortest-path tree on a grid of ``cell`` [m] over its window (the box of its
   start and goal, ``margin`` [m] wider, inside the arena), rooted at its goal. Each cell
   costs its length times ``1 + wall·[inside a disc's plan clearance] + goal_cost·(the other
   vehicles' goals within goal_radius)``: the discs' dilations are walls, dear but not
   forbidden (a vehicle pushed into one by the shield finds its way out), and the other
   vehicles' goals, where they will park, are avoided where a way around is cheap. 8-connected
   cells, Dijkstra's algorithm (compiled with numba when it is installed).
2. **The carrot**: from the cell of the front point, ``look`` cells along the tree toward the
   goal (``look·cell`` to ``√2·look·cell`` [m] ahead, 0.5–0.71 m by default); the goal itself
   once that walk reaches the goal's cell, or within ``near`` [m] of the goal.
3. **The detour toward the carrot**: the go mode's heading is the free heading nearest the
   carrot's direction (the detour's gap search, :func:`~.resolve._gap`, on the segment to the
   carrot), its progress is measured toward the carrot, and its stall follows only *vehicles*
   (a disc's way around is the field's). The error law (10) sees is the tracking error turned
   toward that heading, its norm kept (the detour's ``z̃' = Rot(ψ) z̃``), so ‖u‖ <= mu_bar as
   before: the shield's hypothesis holds, and the filter, its design and its certificate are
   unchanged.

The policy is given the map after each reset by ``policy.on_reset(world)``
(:func:`~unicycle_env.train.rollout.run_episodes`, behind eval, compare and certify, calls it;
a loop of one's own calls it with the World it steps). Only set-point references are planned
for (a vehicle with a moving reference keeps the detour rule's reference); a rule
``"navigate"`` policy that was never given a map refuses to act.

Parameters (defaults for ``goals``' iRobot Create and 0.5 m discs):

====================  =======  ====  ========================================================
parameter             default  unit  meaning
====================  =======  ====  ========================================================
``cell``              0.1      m     side of the grid's cells, in [0.01, 1]
``margin``            6.0      m     window around the start and the goal
``plan_clearance``    0.66     m     distance from a disc's centre that is a wall (the
                                     detour's static clearance, 0.62 m, and 0.04 m more)
``wall``              50.0     -     extra cost of a cell inside a wall
``goal_cost``         3.0      -     extra cost of a cell per other vehicle's goal near it
``goal_radius``       0.75     m     what "near" means
``look``              5        -     cells from the front point to the carrot, in [1, 100]
``near``              0.5      m     distance to the goal within which it is the carrot
====================  =======  ====  ========================================================
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from typing import Any

import numpy as np

try:  # pragma: no cover - depends on the installation
    import numba
except ImportError:  # pragma: no cover
    numba = None  # type: ignore[assignment, unused-ignore]

__all__ = ["NAVIGATE_DEFAULTS", "StaticMap", "Fields", "plan_fields", "shortest_path_tree",
           "MIN_CELL", "MAX_CELL", "MAX_LOOK", "MAX_GRID_CELLS", "MAX_TREE_CELLS"]

NAVIGATE_DEFAULTS = {"cell": 0.1, "margin": 6.0, "plan_clearance": 0.66, "wall": 50.0,
                     "goal_cost": 3.0, "goal_radius": 0.75, "look": 5, "near": 0.5}
"""The navigation rule's parameters and their defaults (module docstring)."""

MIN_CELL, MAX_CELL = 0.01, 1.0
"""The range of ``cell`` [m]: finer grids cost memory and time as 1/cell², coarser ones miss
the passages between 0.5 m discs."""
MAX_LOOK = 100
"""The largest ``look`` [cells] (the carrot is walked to at every call)."""
MAX_GRID_CELLS = 16_000_000
"""The most cells a world's grid may have (16 M floats, 128 MB); beyond it :func:`plan_fields`
refuses."""
MAX_TREE_CELLS = 500_000_000
"""The most cells the trees of one batch may have (2 GB; one world of ``goals`` N = 1,024 has
about 120 M at the defaults); beyond it :func:`plan_fields` refuses."""

_DX = np.array([1, -1, 0, 0, 1, 1, -1, -1], dtype=np.int64)
_DY = np.array([0, 0, 1, -1, 1, -1, 1, -1], dtype=np.int64)
_STEP = np.array([1.0, 1.0, 1.0, 1.0, math.sqrt(2.0), math.sqrt(2.0), math.sqrt(2.0),
                  math.sqrt(2.0)])


def _tree(cost: np.ndarray, goal: int, nxt: np.ndarray) -> None:
    """Dijkstra on the 8-connected grid ``cost`` ``(nx, ny)`` (per unit length, >= 1) from
    the cell ``goal`` (flat index); ``nxt`` ``(nx·ny,)`` receives each cell's next cell toward
    the goal (the goal: itself; a cell the search does not reach: itself)."""
    nx, ny = cost.shape
    n = nx * ny
    dist = np.full(n, np.inf)
    done = np.zeros(n, dtype=np.bool_)
    for c in range(n):
        nxt[c] = c
    dist[goal] = 0.0
    heap = [(0.0, goal)]
    while len(heap) > 0:
        d, c = heapq.heappop(heap)
        if done[c]:
            continue
        done[c] = True
        cx, cy = c // ny, c % ny
        cc = cost[cx, cy]
        for k in range(8):
            ax, ay = cx + _DX[k], cy + _DY[k]
            if ax < 0 or ax >= nx or ay < 0 or ay >= ny:
                continue
            a = ax * ny + ay
            if done[a]:
                continue
            nd = d + _STEP[k] * 0.5 * (cc + cost[ax, ay])
            if nd < dist[a]:
                dist[a] = nd
                nxt[a] = c
                heapq.heappush(heap, (nd, a))


_tree_c = _tree if numba is None else numba.njit(cache=True)(_tree)


def shortest_path_tree(cost: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """``(nx, ny)`` int32: for each cell of the grid ``cost`` (a cell's cost per unit length,
    finite and >= 1) the flat index of its next cell on a shortest 8-connected path to the
    cell ``goal`` (Dijkstra; the goal points to itself)."""
    cost = np.ascontiguousarray(cost, dtype=float)
    if cost.ndim != 2 or not cost.size:
        raise ValueError(f"cost must be a non-empty 2-d grid, got shape {cost.shape}")
    if not (np.isfinite(cost).all() and (cost >= 1.0).all()):
        raise ValueError("cost must be finite and >= 1 in every cell")
    gx, gy = (int(v) for v in goal)
    if not (0 <= gx < cost.shape[0] and 0 <= gy < cost.shape[1]):
        raise ValueError(f"goal {goal} is outside the grid of shape {cost.shape}")
    nxt = np.empty(cost.size, dtype=np.int32)
    _tree_c(cost, gx * cost.shape[1] + gy, nxt)
    return nxt.reshape(cost.shape)


@dataclasses.dataclass(frozen=True)
class StaticMap:
    """What a planner may know of a batch of B worlds at reset: the static discs and the
    vehicles' goals.

    Attributes:
        discs: ``(B, M, 2)`` centres of the static obstacles [m].
        goals: ``(B, N, 2)`` set-points of the vehicles' front points [m].
        planned: ``(N,)`` whether a vehicle's reference is a set-point (only those are planned
            for).
        arena: the half-width of the square the vehicles must stay in [m].
    """

    discs: np.ndarray
    goals: np.ndarray
    planned: np.ndarray
    arena: float

    @classmethod
    def of_world(cls, world: Any) -> StaticMap:
        """The map of a :class:`~unicycle_env.world.World` (its state at reset)."""
        amp = np.asarray(world.ref["amp"], dtype=float)  # (B, N, 2); a set-point's is 0
        return cls(discs=np.array(world.obstacles, dtype=float),
                   goals=np.array(world.references()[0], dtype=float),
                   planned=np.all(amp == 0.0, axis=(0, 2)),
                   arena=float(world.bounds["arena"]))


@dataclasses.dataclass(frozen=True)
class Fields:
    """The shortest-path trees of a batch's vehicles (rows ``b·N + i``), each on its window.

    Attributes:
        cell: the grid's cell [m]; lo: ``(2,)`` the grid's lower corner [m].
        origin: ``(R, 2)`` int, the window's first cell; shape: ``(R, 2)`` int, its cells.
        offset: ``(R,)`` int, where a row's tree starts in ``nxt``; nxt: the trees, flat
            (a cell's next cell, an index into its own window).
        goals: ``(R, 2)`` [m]; planned: ``(R,)`` rows with a tree.
    """

    cell: float
    lo: np.ndarray
    origin: np.ndarray
    shape: np.ndarray
    offset: np.ndarray
    nxt: np.ndarray
    goals: np.ndarray
    planned: np.ndarray

    def carrot(self, z: np.ndarray, look: int, near: float) -> np.ndarray:
        """``(R, 2)`` the point [m] ``look`` cells ahead on each row's tree from the front
        point ``z`` ``(R, 2)`` [m]; the goal within ``near`` [m] of it, or without a tree."""
        z = np.asarray(z, dtype=float)
        if z.shape != self.goals.shape:
            raise ValueError(f"front points of shape {z.shape} for {len(self.goals)} planned "
                             f"rows: give one row per vehicle of the mapped worlds (b·N + i)")
        k = np.floor((z - self.lo) / self.cell)
        k = np.where(np.isfinite(k), k, 0.0).astype(np.int64) - self.origin
        k = np.clip(k, 0, self.shape - 1)
        flat = k[:, 0] * self.shape[:, 1] + k[:, 1]
        for _ in range(look):
            flat = self.nxt[self.offset + flat]
        kx, ky = flat // self.shape[:, 1], flat % self.shape[:, 1]
        point = self.lo + (self.origin + np.stack([kx, ky], axis=1) + 0.5) * self.cell
        at_goal = self.nxt[self.offset + flat] == flat  # the walk ended at the goal's cell
        goal_near = np.sum((z - self.goals) ** 2, axis=1) < near * near
        return np.where((self.planned & ~goal_near & ~at_goal)[:, None], point, self.goals)


def plan_fields(m: StaticMap, starts: np.ndarray, *, cell: float, margin: float,
                plan_clearance: float, wall: float, goal_cost: float,
                goal_radius: float) -> Fields:
    """The trees of every planned vehicle of ``m`` from its front point ``starts``
    ``(B, N, 2)`` [m] (module docstring, step 1)."""
    B, N = m.goals.shape[:2]
    W = m.arena - 0.2  # (the arena's edge ends an episode: planned 0.2 m inside it)
    n = max(int(math.ceil(2.0 * W / cell)), 1)
    if n * n > MAX_GRID_CELLS:
        raise ValueError(f"navigation cell {cell} m gives a grid of {n}×{n} cells over the "
                         f"arena (half-width {m.arena:g} m), more than {MAX_GRID_CELLS:,}; "
                         f"give a larger cell")
    lo = np.array([-W, -W])
    centres = -W + (np.arange(n) + 0.5) * cell
    origin = np.zeros((B * N, 2), dtype=np.int64)
    shape = np.ones((B * N, 2), dtype=np.int64)
    offset = np.zeros(B * N, dtype=np.int64)
    trees: list[np.ndarray] = []
    at = 0
    for b in range(B):
        walls = np.zeros((n, n), dtype=bool)  # the discs' dilations, once per world
        for d in m.discs[b]:
            _stamp(walls, d, plan_clearance, lo, cell, centres)
        crowd = np.zeros((n, n))  # how many goals are near each cell
        for g in m.goals[b]:
            _stamp(crowd, g, goal_radius, lo, cell, centres, add=True)
        for i in range(N):
            r = b * N + i
            if not m.planned[i]:
                trees.append(np.zeros(1, dtype=np.int32))
                offset[r] = at
                at += 1
                continue
            a, g = starts[b, i], m.goals[b, i]
            k0 = np.clip(np.floor((np.minimum(a, g) - margin - lo) / cell), 0, n - 1)
            k1 = np.clip(np.floor((np.maximum(a, g) + margin - lo) / cell), 0, n - 1)
            k0 = np.where(np.isfinite(k0), k0, 0).astype(np.int64)
            k1 = np.where(np.isfinite(k1), k1, n - 1).astype(np.int64)
            win = (slice(k0[0], k1[0] + 1), slice(k0[1], k1[1] + 1))
            size = int((k1[0] - k0[0] + 1) * (k1[1] - k0[1] + 1))
            if at + size > MAX_TREE_CELLS:
                raise ValueError(f"the trees of this batch pass {MAX_TREE_CELLS:,} cells "
                                 f"(4 bytes each): give a larger navigation cell, a margin "
                                 f"smaller than {margin:g} m, or smaller batches")
            ox, oy = centres[win[0], None] - g[0], centres[None, win[1]] - g[1]
            own = ox * ox + oy * oy < goal_radius * goal_radius  # its own goal is no crowd
            cost = 1.0 + wall * walls[win] + goal_cost * (crowd[win] - own)
            kg = np.clip(np.floor((g - lo) / cell).astype(np.int64) - k0, 0,
                         np.array(cost.shape) - 1)
            tree = shortest_path_tree(cost, (int(kg[0]), int(kg[1])))
            origin[r], shape[r], offset[r] = k0, cost.shape, at
            trees.append(tree.ravel())
            at += tree.size
    return Fields(cell=float(cell), lo=lo, origin=origin, shape=shape, offset=offset,
                  nxt=np.concatenate(trees) if trees else np.zeros(0, np.int32),
                  goals=m.goals.reshape(B * N, 2).copy(),
                  planned=np.tile(np.asarray(m.planned, bool), B))


def _stamp(grid: np.ndarray, c: np.ndarray, radius: float, lo: np.ndarray, cell: float,
           centres: np.ndarray, add: bool = False) -> None:
    """Mark (or count, ``add``) the cells of ``grid`` whose centres lie within ``radius`` of
    the point ``c``."""
    n = grid.shape[0]
    p = int(math.ceil(radius / cell)) + 1
    k = np.floor((np.asarray(c, dtype=float) - lo) / cell)
    if not np.isfinite(k).all():
        return
    i0, j0 = int(max(k[0] - p, 0)), int(max(k[1] - p, 0))
    i1, j1 = int(min(k[0] + p + 1, n)), int(min(k[1] + p + 1, n))
    if i0 >= i1 or j0 >= j1:
        return
    dx, dy = centres[i0:i1, None] - c[0], centres[None, j0:j1] - c[1]
    inside = dx * dx + dy * dy < radius * radius
    if add:
        grid[i0:i1, j0:j1] += inside
    else:
        grid[i0:i1, j0:j1] |= inside

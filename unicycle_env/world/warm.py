"""Compile the entry kernels of :mod:`.kernels` ahead of use, into numba's on-disk cache.

A kernel is compiled at its first call in a process that finds it missing from the cache
(the first step after an install or an edit of its sources: tens of seconds for the stages of
:func:`.kernels.run_for`), and loaded by every later process. Warming compiles each entry kernel
once, before the work that needs it, so that test workers, subprocess envs, Ray workers or a
cluster image start with every kernel loaded, none compiling the same one as its neighbour.
(The serial and the parallel stages share one compiled body, :func:`.kernels._worlds`: in one
process the parallel kernel costs a small loop around it.)

``python -m unicycle_env.world.warm`` warms every kernel and prints, per kernel, whether it
was loaded or compiled and the seconds it took; with the numpy backend (``UNICYCLE_BACKEND=
numpy``) or without numba there is nothing to compile and it says so.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

import numpy as np

from . import kernels

__all__ = ["warm", "missing", "main"]


def warm(names: Sequence[str] = tuple(kernels.ENTRY_KERNELS)) -> dict[str, dict[str, float]]:
    """Reach each kernel of ``names`` through the package's public paths (a World's step and
    reset; a Python filter for the epilogue; :data:`.kernels.PARALLEL_MIN_WORLDS` worlds for the
    parallel stages), compiling what the cache lacks. Returns ``{name: {"hits", "misses",
    "seconds"}}`` (numba's dispatcher statistics: misses > 0 means compiled here); ``{}``
    when the compiled kernels are off (:func:`.kernels.enabled`)."""
    unknown = sorted(set(names) - set(kernels.ENTRY_KERNELS))
    if unknown:
        raise ValueError(f"names must be kernels of {sorted(kernels.ENTRY_KERNELS)}, got "
                         f"{unknown}")
    if not kernels.enabled():
        return {}
    from ..safety import SafetyFilter
    from .world import World

    class _Nominal(SafetyFilter):
        """A Python filter returning the nominal input (reaches the epilogue kernel)."""

        def filter(self, inputs):  # noqa: D102 - SafetyFilter's
            return inputs.u_nominal

    worlds = {"run": lambda: World("crossing", 1),
              "run_parallel": lambda: World("crossing", kernels.PARALLEL_MIN_WORLDS),
              "filter_epilogue": lambda: World("crossing", 1, shield=_Nominal())}
    out = {}
    for name in names:
        start = time.perf_counter()
        world = worlds[name]()
        rng = np.random.default_rng(0)
        world.reset(rng)
        world.step(np.zeros((world.B, world.N, 2)), rng)
        stats = kernels.ENTRY_KERNELS[name].stats
        out[name] = {"hits": float(sum(stats.cache_hits.values())),
                     "misses": float(sum(stats.cache_misses.values())),
                     "seconds": time.perf_counter() - start}
    return out


def missing(names: Sequence[str] = tuple(kernels.ENTRY_KERNELS)) -> list[str]:
    """The kernels of ``names`` that a process would compile at their first call: numba's
    on-disk index holds no entry of them for these sources (:data:`.kernels.SOURCE_STAMP`), or
    there is no cache (no writable folder: every process compiles). Reads the index files only,
    compiles nothing; ``[]`` when the compiled kernels are off."""
    if not kernels.enabled():
        return []
    out = []
    for name in names:
        index = getattr(getattr(kernels.ENTRY_KERNELS[name], "_cache", None), "_cache_file",
                        None)
        try:
            cached = index is not None and bool(index._load_index())
        except Exception:  # noqa: BLE001 - an unreadable index: numba compiles again too
            cached = False
        if not cached:
            out.append(name)
    return out


def main() -> int:
    """Warm every kernel; one line per kernel on stdout."""
    if not kernels.enabled():
        print("the compiled kernels are off (numba missing or UNICYCLE_BACKEND=numpy): nothing "
              "to compile")
        return 0
    for name, s in warm().items():
        how = "compiled" if s["misses"] else "loaded from the cache"
        print(f"{name}: {how} in {s['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Compile the entry kernels of :mod:`.kernels` ahead of use, into numba's on-disk cache.

A kernel is compiled at its first call in a process that finds it missing from the cache
(the first step after an install or an edit of its sources: tens of seconds for the stages of
:func:`.kernels.run_for`), and loaded by every later process. Warming compiles each entry kernel
once, before the work that needs it, so that test workers, subprocess envs, Ray workers or a
cluster image start with every kernel loaded, none compiling the same one as its neighbour.
(The serial kernel inlines the stages of a world, :func:`.kernels._worlds`; the parallel one
calls them as one function per chunk of worlds: about 30 s and 22 s from an empty cache here.)

``python -m unicycle_env.world.warm [NAME ...]`` warms the kernels named (default: every one)
and prints, per kernel, whether it was loaded or compiled and the seconds it took; with the
numpy backend (``UNICYCLE_BACKEND=numpy``) or without numba there is nothing to compile and it
says so. :func:`missing` lists what a process would compile, compiling nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import numpy as np

from . import kernels

__all__ = ["warm", "missing", "main"]


def _names(names: str | Sequence[str]) -> list[str]:
    """``names`` as a list of :data:`.kernels.ENTRY_KERNELS` keys (one name may be a string);
    ``ValueError`` naming the unknown ones."""
    if isinstance(names, (bytes, bytearray)):
        raise ValueError(f"names must be kernel names (strings), got {names!r}")
    names = [names] if isinstance(names, str) else list(names)
    unknown = [n for n in names if not isinstance(n, str) or n not in kernels.ENTRY_KERNELS]
    if unknown:
        raise ValueError(f"names must be kernels of {sorted(kernels.ENTRY_KERNELS)}, got "
                         f"{unknown!r}")
    return names


def warm(names: str | Sequence[str] = tuple(kernels.ENTRY_KERNELS),
         ) -> dict[str, dict[str, float]]:
    """Reach each kernel of ``names`` through the package's public paths (a World's step and
    reset; a Python filter for the epilogue; :data:`.kernels.PARALLEL_MIN_WORLDS` worlds for the
    parallel stages), compiling what the cache lacks. Returns ``{name: {"hits", "misses",
    "seconds"}}`` (numba's dispatcher statistics: misses > 0 means compiled here); ``{}``
    when the compiled kernels are off (:func:`.kernels.enabled`)."""
    names = _names(names)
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


def missing(names: str | Sequence[str] = tuple(kernels.ENTRY_KERNELS)) -> list[str]:
    """The kernels of ``names`` that a process would compile at their first call: numba's
    on-disk cache holds no entry of them for these sources, this machine and this code
    (:func:`.kernels.cached`), or there is no cache (no writable folder: every process
    compiles). Reads the index files only, compiles nothing; ``[]`` when the compiled kernels
    are off."""
    names = _names(names)
    if not kernels.enabled():
        return []
    return [name for name in names if not kernels.cached(name)]


def main(argv: Sequence[str] | None = None) -> int:
    """Warm the kernels named (default every one); one line per kernel on stdout."""
    parser = argparse.ArgumentParser(prog="python -m unicycle_env.world.warm",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", metavar="NAME", help="kernels to warm: "
                        f"{', '.join(kernels.ENTRY_KERNELS)} (default: every one)")
    args = parser.parse_args(argv)
    try:
        names = _names(args.names or tuple(kernels.ENTRY_KERNELS))
    except ValueError as exc:
        parser.error(str(exc))
    if not kernels.enabled():
        print("the compiled kernels are off (numba missing or UNICYCLE_BACKEND=numpy): nothing "
              "to compile")
        return 0
    for name, s in warm(names).items():
        how = "compiled" if s["misses"] else "loaded from the cache"
        print(f"{name}: {how} in {s['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

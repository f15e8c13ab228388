"""Module-level unit functions for the Ray tests (a worker imports them by name)."""

from __future__ import annotations

import os
from pathlib import Path


def square(x: int) -> int:
    return x * x


def die_once(x: int, marker: str) -> int:
    """Kill the worker process on the first call for ``x`` (a worker crash, not an exception);
    the retry finds the marker and returns."""
    path = Path(marker) / f"{x}.died"
    if not path.exists():
        path.write_text(str(os.getpid()))
        os._exit(1)
    return x * x


def kernel_misses() -> dict:
    """Step the single env (the serial stages' kernel) and return how many kernel signatures
    this process compiled instead of loading from numba's cache."""
    import gymnasium as gym

    import unicycle_env  # noqa: F401
    from unicycle_env.world import kernels as _accel

    env = gym.make("unicycle_env/Tracking-v0")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    return {name: sum(_accel.ENTRY_KERNELS[name].stats.cache_misses.values())
            for name in ("run",)}

"""numba's on-disk cache hits across processes: a second process compiles no kernel.

Each kernel of :mod:`unicycle_env.world.kernels` called from Python is cached on disk; the first
process compiles it, every later one (a subprocess env, a Ray worker, the next command) loads
it. The evidence is numba's own dispatcher statistics (``stats.cache_hits`` and
``cache_misses`` per signature), not timing. The ``slow`` test starts from a cache folder of
its own (``NUMBA_CACHE_DIR``); the quick one uses the checkout's, as every command does.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from unicycle_env.world import kernels as _accel

pytestmark = [pytest.mark.skipif(not _accel.enabled(), reason="the compiled kernels are off"),
              pytest.mark.e2e]  # fresh processes that load or compile every kernel

ROOT = Path(__file__).resolve().parents[2]

# Every entry kernel, through the package's public paths: the single env (the serial stages in
# one call, a reset's sensing), World.step of one world with a Python filter (the stages split
# around it), the vector env at PARALLEL_MIN_WORLDS worlds (the parallel kernel, with the
# CBF-QP filter: the QP inside the step).
SCRIPT = r"""
import json
import gymnasium as gym
import numpy as np
import unicycle_env
from unicycle_env.world import kernels as _accel

env = gym.make("unicycle_env/Tracking-v0")
env.reset(seed=0)
for _ in range(3):
    env.step(env.action_space.sample())
from unicycle_env.safety import SafetyFilter
from unicycle_env.world import World

class Mine(SafetyFilter):
    def filter(self, inputs):
        return inputs.u_nominal

w = World("crossing", 1, shield=Mine())
w.reset(np.random.default_rng(0))
w.step(np.zeros((1, w.N, 2)), np.random.default_rng(0))
venv = gym.make_vec("unicycle_env/Tracking-v0", num_envs=_accel.PARALLEL_MIN_WORLDS,
                    vectorization_mode="vector_entry_point", scenario="crossing", agents="all",
                    shield="cbf-qp")
venv.reset(seed=0)
for _ in range(3):
    venv.step(venv.action_space.sample())
print(json.dumps({name: [sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values()),
                         len(d.signatures)] for name, d in _accel.ENTRY_KERNELS.items()}))
"""


def _python(code: str, cache: Path | None, timeout: float) -> Any:
    """The JSON of the last line ``code`` prints in a fresh process on the compiled backend,
    with numba's cache in ``cache`` (None: the checkout's)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("UNICYCLE_BACKEND", None)
    env.pop("NUMBA_CACHE_DIR", None)
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = str(cache)
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def _run(cache: Path | None) -> dict:
    return _python(SCRIPT, cache, 600)


def _files(cache: Path) -> dict[str, int]:
    return {str(p.relative_to(cache)): p.stat().st_size for p in cache.rglob("*")
            if p.is_file() and p.suffix in (".nbi", ".nbc")}


def _check_second(second: dict) -> None:
    assert set(second) == set(_accel.ENTRY_KERNELS)
    for name, (hits, misses, signatures) in second.items():
        assert misses == 0, f"{name} was compiled again in a second process: {second}"
        assert hits >= 1, f"{name} was not loaded from the cache: {second}"
        # Every path passes the same argument types (dtypes, layouts, read-only flags), so a
        # kernel is compiled once, not once per path (each specialisation costs a compile).
        assert signatures == 1, f"{name} has {signatures} specialisations: {second}"


@pytest.mark.slow
def test_a_second_process_loads_every_kernel_and_compiles_none(tmp_path):
    """From an empty cache of its own: the first process compiles every kernel, the second
    none (``slow``: the first compiles everything, about 35 s)."""
    first = _run(tmp_path)
    assert set(first) == set(_accel.ENTRY_KERNELS)
    compiled = {name for name, (_, misses, _) in first.items() if misses}
    assert compiled == set(_accel.ENTRY_KERNELS), first  # the script reaches every kernel
    files = _files(tmp_path)
    _check_second(_run(tmp_path))
    # Bounded: the second process added no entry (same files, same sizes).
    assert _files(tmp_path) == files


def _missing(cache: Path | None) -> list:
    return _python("import json; from unicycle_env.world.warm import missing; "
                   "print(json.dumps(missing()))", cache, 120)


def test_missing_names_what_a_cache_lacks_without_compiling(tmp_path):
    """An empty cache lacks every kernel, and asking compiles nothing (no file written); the
    checkout's cache, once a process has stepped every kernel, lacks none; an index whose data
    file is gone, or whose entries are for another machine, is lacking."""
    assert _missing(tmp_path) == list(_accel.ENTRY_KERNELS)
    assert _files(tmp_path) == {}
    _run(None)
    assert _missing(None) == []
    import pickle
    import shutil

    own, = [p for p in tmp_path.iterdir() if p.is_dir()]  # numba's folder for these sources
    # the index of these sources (its name holds the line of _run: an edit leaves older ones)
    name = _accel.ENTRY_KERNELS["run"]._cache._cache_file._index_name
    src = ROOT / "unicycle_env" / "world" / "__pycache__" / name
    shutil.copy(src, own / src.name)  # the index without its data files
    assert "run" in _missing(tmp_path)
    for f in src.parent.glob(src.name[:-len(".nbi")] + ".*.nbc"):
        shutil.copy(f, own / f.name)
    assert "run" not in _missing(tmp_path)  # the checkout's entries, data included
    with open(own / src.name, "rb") as fh:
        version = pickle.load(fh)
        stamp, overloads = pickle.loads(fh.read())
    foreign = {(k[0], ("other-cpu", "", ""), k[2]): v for k, v in overloads.items()}
    with open(own / src.name, "wb") as fh:
        pickle.dump(version, fh)
        fh.write(pickle.dumps((stamp, foreign)))
    assert "run" in _missing(tmp_path)  # entries for another machine only


def test_a_later_process_loads_every_kernel_from_the_checkouts_cache():
    """The same claim on numba's own cache beside the sources (what every command uses): a
    process that finds a kernel missing compiles it (the first after an install), the one
    after it compiles none and writes no new entry."""
    first = _run(None)
    assert set(first) == set(_accel.ENTRY_KERNELS)
    files = _files(ROOT / "unicycle_env")
    _check_second(_run(None))
    assert _files(ROOT / "unicycle_env") == files

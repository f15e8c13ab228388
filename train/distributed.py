"""Work units on Ray (``--ray [local|auto|ADDRESS]``, ``--workers N``), or one after another here.

A command cuts its work into deterministic units — each seeded from the run's seed and the
unit's index alone, so the result of a unit does not depend on where or when it runs — and
hands them to :func:`run_units` with a callback that records each finished unit (the command's
checkpoint). Without ``--ray`` the units run in this process, in order (the default; nothing
extra is needed). With ``--ray`` each unit is a Ray task: ``local`` starts a Ray instance on this
machine (``--workers`` CPUs, default all), ``auto`` joins the cluster this machine belongs to
(``ray start --head`` / ``ray start --address ...``), any other value is a cluster address.
At most ``--workers`` tasks are in flight; a task whose worker dies is retried by Ray
(``max_retries``); finished units are recorded as they arrive, in whatever order, so an
interrupted driver resumes from its checkpoint without losing or counting a unit twice.

Workers import the package from the driver's environment (the same checkout or install on
every machine) and load the run's ``--plugin`` files before a unit runs.

Needs the ``distributed`` extra (``ray``); the options are checked before Ray is imported.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["ray_field", "workers_field", "check_ray_options", "init_ray", "run_units",
           "MAX_RETRIES", "WHERE"]

WHERE = ("ray", "workers")
"""The options that say where the units run, not what they compute: never recorded in a run's
options, so a run started here resumes on Ray and the other way round, with the same results."""

MAX_RETRIES = 3
"""How often Ray reruns a unit whose worker died (a unit that raises is not rerun: a bug or a
bad option would fail the same way again)."""


def ray_field() -> Any:
    """The ``--ray`` option of a command's dataclass."""
    return dataclasses.field(default=None, metadata={
        "help": "run the work units as Ray tasks: local (a Ray instance on this machine), auto "
                "(the cluster this machine joined with ray start) or a cluster ADDRESS; "
                "default: one after another in this process (needs the distributed extra)"})


def workers_field() -> Any:
    """The ``--workers`` option (with ``--ray``)."""
    return dataclasses.field(default=None, metadata={
        "help": "with --ray: at most this many units in flight (and, for --ray local, the CPUs "
                "of the local instance) [-]; default: the cluster's CPUs", "min": 1})


def check_ray_options(ray: str | None, workers: int | None) -> None:
    """``ValueError`` for ``--workers`` without ``--ray``, an empty ``--ray``, or ``--ray``
    without the ``distributed`` extra — before any work and before Ray is imported."""
    if workers is not None and ray is None:
        raise ValueError("--workers is an option of --ray (give --ray local, auto or an "
                         "address)")
    if ray is None:
        return
    if ray not in ("local", "auto") and not re.fullmatch(r"(ray://)?[\w.\-\[\]:]+:\d+", ray):
        raise ValueError(f"--ray must be local, auto or a cluster address HOST:PORT (such as "
                         f"10.0.0.5:6379, or ray://HOST:PORT), got {ray!r}")
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise ValueError("--ray needs the 'distributed' extra (pip install -c constraints.txt "
                         "-e .[distributed])")


def _init(ray_module: Any, address: str, workers: int | None) -> None:
    if ray_module.is_initialized():
        return
    import unicycle_env  # the folder that holds the package (the checkout, or site-packages)

    here = os.path.dirname(os.path.dirname(os.path.abspath(unicycle_env.__file__)))
    # One thread per task: Ray counts a task as one CPU, and the compiled step would otherwise
    # spread every batch over all cores (numba's prange), several tasks fighting for them.
    runtime = {"env_vars": {"PYTHONPATH": os.pathsep.join(
        p for p in (here, os.environ.get("PYTHONPATH", "")) if p), "NUMBA_NUM_THREADS": "1"}}
    if address == "local":  # a new instance here, never a cluster RAY_ADDRESS points to
        ray_module.init(address="local", num_cpus=workers, include_dashboard=False,
                        log_to_driver=False, runtime_env=runtime)
    else:
        ray_module.init(address=address, log_to_driver=False, runtime_env=runtime)


def init_ray(address: str, workers: int | None = None) -> None:
    """Connect to Ray as :func:`run_units` does (``address``: ``local``, ``auto`` or a cluster
    address; ``workers``: the CPUs of a ``local`` instance), the checkout on the workers'
    ``PYTHONPATH`` and one numba thread per task; nothing if Ray is already initialised. For
    drivers that hand their units to Ray themselves (``unicycle sweep``: Ray Tune)."""
    import ray as ray_module

    _init(ray_module, address, workers)


def _call(fn: Callable, args: tuple, plugin: str) -> Any:
    """Run one unit in a worker: the run's plugins first, then ``fn(*args)``."""
    from .plugins import load_plugins

    load_plugins([plugin])
    return fn(*args)


def run_units(units: Sequence[tuple[Any, tuple]], fn: Callable, on_done: Callable[[Any, Any],
              None], *, ray: str | None = None, workers: int | None = None,
              plugin: str = "") -> None:
    """Run ``fn(*args)`` for each ``(key, args)`` of ``units`` and call ``on_done(key,
    result)`` as each finishes: here, in order, without ``ray``; as Ray tasks otherwise (at
    most ``workers`` in flight, default the cluster's CPUs; ``fn`` must be importable by the
    workers, a module-level function). ``fn`` must not need the driver's state: progress is
    reported by ``on_done``."""
    if ray is None:
        for key, args in units:
            on_done(key, fn(*args))
        return
    if not units:  # nothing left (a finished run started again): no Ray to start
        return
    import ray as ray_module

    _init(ray_module, ray, workers)
    task = ray_module.remote(max_retries=MAX_RETRIES)(_call)
    cap = workers or max(1, int(ray_module.cluster_resources().get("CPU", 1)))
    pending = list(units)[::-1]
    flying: dict = {}
    while pending or flying:
        while pending and len(flying) < cap:
            key, args = pending.pop()
            flying[task.remote(fn, args, plugin)] = key
        ready, _ = ray_module.wait(list(flying), num_returns=1)
        for ref in ready:
            key = flying.pop(ref)
            try:
                result = ray_module.get(ref)
            except ray_module.exceptions.RayTaskError as exc:
                # A unit raised: the run stops with the unit's own error, as it would here,
                # and the units in flight are cancelled (the finished ones are recorded).
                for other in flying:
                    ray_module.cancel(other, force=True)
                cause = getattr(exc, "cause", None)
                if isinstance(cause, Exception):
                    raise cause from None
                raise
            on_done(key, result)

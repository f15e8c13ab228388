"""Progress of the long commands on stderr, counting the work the user asked for (episodes,
units, timesteps, scenarios, iterations, trials).

In a terminal: one live line (a tqdm bar), refreshed at most every :data:`TTY_INTERVAL`
seconds. Elsewhere (a log file, a pipe, CI): a plain line when the work starts, at most one
every :data:`LOG_INTERVAL` seconds while it runs, and one at the end — never one per batch. A
line reads::

    eval: 3/10 episodes (45 %), 120000 steps, 4100 steps/s, 0:29 elapsed, ETA 0:36 [shield=none]

The count never exceeds the total (work done beyond it, such as a training run's last whole
rollout, is not counted), the share never exceeds 100 % and the ETA is never negative: ``?``
until something is done. ``steps`` are environment steps of one episode (a batch of B
episodes stepped once is B steps); a progress that knows how many steps the work left will
take (``steps_total``) moves and estimates its ETA between two finished episodes too.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

__all__ = ["LOG_INTERVAL", "TTY_INTERVAL", "Progress", "Counter", "write", "duration"]

LOG_INTERVAL = 10.0
"""Seconds between two progress lines when stderr is not a terminal [s]."""
TTY_INTERVAL = 0.5
"""Seconds between two refreshes of the live line in a terminal [s]."""

_ACTIVE: list = []
"""The progress lines drawn as live terminal bars (messages go around them: :func:`write`)."""


def _now() -> float:
    return time.monotonic()


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def duration(seconds: float | None) -> str:
    """``seconds`` as ``M:SS`` or ``H:MM:SS`` (``?`` for None or a non-finite value)."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = int(round(max(seconds, 0.0)))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def write(text: str, stream: TextIO | None = None) -> None:
    """Print a message line on ``stream`` (default stderr) without breaking a live bar."""
    stream = stream or sys.stderr
    if any(p.stream is stream for p in _ACTIVE):
        from tqdm import tqdm

        tqdm.write(text, file=stream)
        return
    print(text, file=stream, flush=True)


_COMPILE_NOTE: dict[str, Any] = {"label": None, "stream": None}
"""The label and stream of the progress shown last (label None: quiet): where a compile of the
step kernels is said (:func:`_on_compile`)."""


def _listen_compiles(label: str | None, stream: TextIO) -> None:
    """Say, under this progress, when the process is about to compile a step kernel
    (:data:`unicycle_env.world.kernels.COMPILE_HOOKS`), so the first step's wait is explained;
    ``label`` None: say nothing (``--quiet``)."""
    from unicycle_env.world import kernels

    _COMPILE_NOTE.update(label=label, stream=stream)
    if _on_compile not in kernels.COMPILE_HOOKS:
        kernels.COMPILE_HOOKS.append(_on_compile)


def _on_compile(name: str, cacheable: bool) -> None:
    """The line said when the step kernel ``name`` is compiled (see :func:`_listen_compiles`)."""
    label, stream = _COMPILE_NOTE["label"], _COMPILE_NOTE["stream"]
    if label is None:
        return
    if cacheable:
        text = (f"{label}: compiling the step kernel {name}, which numba's cache lacks (the first "
                "run after an install or an edit of its sources): up to about 35 s on 2 cores "
                "(seconds when the process has compiled the other stages kernel), kept for the "
                "next processes (`python -m unicycle_env.world.warm` compiles ahead)")
    else:
        text = (f"{label}: compiling the step kernel {name}, tens of seconds: numba finds no "
                "writable cache folder, so every process compiles it (set NUMBA_CACHE_DIR)")
    write(text, stream)


class Progress:
    """The progress of ``total`` pieces of work (``unit``: ``"episodes"``, ``"units"``, ...),
    ``done`` of them finished before (a resumed run); see the module docstring.

    ``advance(n, steps)`` (or ``advance_episodes`` / ``advance_steps``, as
    :func:`unicycle_env.train.rollout.run_episodes` calls them) counts finished work and
    steps; ``update_to(n)`` sets the count (a training run's timesteps); :meth:`close` (or the
    end of a ``with`` block, or the count reaching the total unless ``auto_close=False``)
    prints the last line.
    ``steps_total``: the steps the work left is expected to take [-], for the share and the ETA
    between two finished pieces; ``note``: text after the line (a string, or a callable
    called when a line is drawn); ``interval``: seconds between two lines without a terminal
    (default :data:`LOG_INTERVAL`); ``enabled=False`` prints nothing (``--quiet``).
    """

    def __init__(self, label: str, total: int, done: int = 0, stream: TextIO | None = None,
                 enabled: bool = True, *, unit: str = "episodes", steps_total: int | None = None,
                 note: str | Callable[[], str] = "", interval: float | None = None,
                 auto_close: bool = True) -> None:
        self.label, self.unit = label, unit
        self.total = max(int(total), 0)
        self.initial = self.n = min(max(int(done), 0), self.total)
        self.raw = self.n  # the count given, beyond the total too (for the rate)
        self.steps = 0
        self.steps_total = steps_total if steps_total and steps_total > 0 else None
        self.note = note
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.interval = LOG_INTERVAL if interval is None else float(interval)
        self.tty = enabled and _isatty(self.stream)
        self.t0 = self.last = _now()
        # Rates and the ETA are measured from the first step counted alone (set-up and the
        # first step's kernel loading excluded) when the steps come one by one, else from t0.
        # (time, share done, steps) the rates start from
        self._base: tuple[float, float | None, int] = (self.t0, None, 0)
        self.closed = False
        self.auto_close = auto_close
        self._bar: Any = None  # the tqdm bar (in a terminal)
        _listen_compiles(label if enabled else None, self.stream)
        if not enabled:
            return
        if self.tty:
            self._bar = _make_bar(label, self.stream, self.text())
            _ACTIVE.append(self)
            self._draw()
        if self.n >= self.total:  # nothing left (a finished run started again): one line
            self.close()
        elif not self.tty:
            self._line()

    # --- counting ------------------------------------------------------------------------
    def advance(self, n: int = 0, steps: int = 0) -> None:
        """``n`` more pieces of work finished, ``steps`` more steps played."""
        if self._base[1] is None and n == 0 and steps > 0:  # the first step, counted alone
            self.steps += int(steps)
            self._base = (_now(), self.fraction(), self.steps)
            self._tick()
            return
        self.steps += int(steps)
        self.raw += int(n)
        self.n = min(self.raw, self.total)
        self._tick(force=n > 0 and self.tty)

    def advance_steps(self, n: int) -> None:
        """``n`` more steps played."""
        self.advance(0, n)

    def advance_episodes(self, n: int) -> None:
        """``n`` more episodes (the unit of work) finished."""
        self.advance(n)

    def update_to(self, n: int) -> None:
        """The count is now ``n`` (clamped to the total)."""
        self.raw = int(n)
        self.n = min(max(self.raw, self.initial), self.total)
        self._tick()

    def set_note(self, note: str | Callable[[], str]) -> None:
        """The text after the line (a string or a callable), from the next line on."""
        self.note = note

    # --- what is shown -------------------------------------------------------------------
    def fraction(self) -> float:
        """The share of the work done, in [0, 1]; 1 only when the count reaches the total."""
        if self.total <= 0:
            return 1.0
        f = self.n / self.total
        if self.steps_total and self.n < self.total:
            f0 = self.initial / self.total
            by_steps = f0 + (1.0 - f0) * min(self.steps / self.steps_total, 1.0)
            f = max(f, min(by_steps, 0.999))
        return min(max(f, 0.0), 1.0)

    def eta(self) -> float | None:
        """Seconds left [s], from the rate so far (``None`` until something is done; 0 when
        the count reaches the total; never negative)."""
        if self.n >= self.total:
            return 0.0
        t, f0, _ = self._base
        f0 = self.initial / self.total if f0 is None else f0
        f, elapsed = self.fraction(), _now() - t
        if f <= f0 or elapsed <= 0:
            return None
        return max(0.0, elapsed * (1.0 - f) / (f - f0))

    def text(self) -> str:
        """The progress line (without the label)."""
        now = _now()
        elapsed = max(now - self.t0, 1e-9)
        parts = [f"{self.n}/{self.total} {self.unit} ({math.floor(100 * self.fraction())} %)"]
        if self.steps:
            t, _, s0 = self._base
            if now - t < 1e-3 or self.steps == s0:  # only the first step so far
                t, s0 = self.t0, 0
            parts.append(f"{self.steps} steps, {(self.steps - s0) / max(now - t, 1e-9):.0f} "
                         "steps/s")
        elif self.raw > self.initial:
            rate = (self.raw - self.initial) / elapsed
            parts.append(f"{rate:.0f} {self.unit}/s" if rate >= 100 else
                         f"{rate:.3g} {self.unit}/s")
        parts.append(f"{duration(elapsed)} elapsed")
        if self.n < self.total:
            parts.append(f"ETA {duration(self.eta())}")
        note = self.note() if callable(self.note) else self.note
        return ", ".join(parts) + (f" [{note}]" if note else "")

    # --- printing ------------------------------------------------------------------------
    def _tick(self, force: bool = False) -> None:
        if not self.enabled or self.closed:
            return
        if self.n >= self.total and self.auto_close:
            self.close()
            return
        now = _now()
        if force or now - self.last >= (TTY_INTERVAL if self.tty else self.interval):
            self.last = now
            self._draw() if self.tty else self._line()

    def _line(self) -> None:
        self.stream.write(f"{self.label}: {self.text()}\n")
        self.stream.flush()

    def _draw(self) -> None:
        bar = self._bar
        bar.n = int(1000 * self.fraction())
        bar.text = self.text()
        bar.refresh()

    def close(self) -> None:
        """Print the last line (once)."""
        if self.closed:
            return
        self.closed = True
        if not self.enabled:
            return
        if self._bar is not None:
            self._draw()
            self._bar.close()
            if self in _ACTIVE:
                _ACTIVE.remove(self)
        else:
            self._line()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _make_bar(label: str, stream: TextIO, text: str = "") -> Any:
    """A tqdm bar that draws ``LABEL: |#####     | TEXT`` (TEXT: :meth:`Progress.text`,
    ``text`` at first)."""
    from tqdm import tqdm

    class Bar(tqdm):
        monitor_interval = 0  # no monitor thread: the bar is refreshed by Progress

        @property
        def format_dict(self):
            return {**super().format_dict, "text": self.text}

    Bar.text = text  # drawn as the bar is made

    try:  # a terminal of no known width (some emulators, a bare pty): 100 columns
        width = os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        width = 0
    size = {"dynamic_ncols": True} if width > 0 else {"ncols": 100, "nrows": 20}
    # disable=False: TQDM_DISABLE (which a quiet BenchMARL run sets) is for the engines' bars
    return Bar(total=1000, desc=label, file=stream, leave=True, mininterval=0, disable=False,
               bar_format="{desc}: |{bar:16}| {text}", **size)


class Counter:
    """Counts the steps and episodes a work unit plays (to return them: a unit on a Ray worker
    reports its work when it finishes) and forwards them to ``progress`` (a :class:`Progress`,
    or None); ``episodes=False`` forwards the steps only (the caller counts its own unit of
    work)."""

    def __init__(self, progress: Progress | None = None, episodes: bool = True) -> None:
        self.progress, self.forward_episodes = progress, episodes
        self.steps = self.episodes = 0

    def advance_steps(self, n: int) -> None:
        """``n`` more steps played."""
        self.steps += n
        if self.progress is not None:
            self.progress.advance_steps(n)

    def advance_episodes(self, n: int) -> None:
        """``n`` more episodes finished."""
        self.episodes += n
        if self.progress is not None and self.forward_episodes:
            self.progress.advance_episodes(n)

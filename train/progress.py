"""A small progress line on stderr (no dependency): episodes and steps done, rate, ETA."""

from __future__ import annotations

import sys
import time

__all__ = ["Progress"]


class Progress:
    """``label: E/N episodes, S steps, R steps/s, ETA``; refreshed at most every 0.5 s."""

    def __init__(self, label: str, total_episodes: int, done_episodes: int = 0,
                 stream=None, enabled: bool = True):
        self.label, self.total = label, total_episodes
        self.episodes, self.steps = done_episodes, 0
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.t0 = self.last = time.monotonic()
        self._print(force=True)

    def advance_steps(self, n: int) -> None:
        self.steps += n
        self._print()

    def advance_episodes(self, n: int) -> None:
        self.episodes += n
        self._print(force=True)

    def _print(self, force: bool = False) -> None:
        now = time.monotonic()
        tty = getattr(self.stream, "isatty", lambda: False)()
        if not self.enabled or (not force and (not tty or now - self.last < 0.5)):
            return
        self.last = now
        rate = self.steps / max(now - self.t0, 1e-9)
        line = (f"{chr(13) if tty else ''}{self.label}: {self.episodes}/{self.total} episodes, "
                f"{self.steps} steps, {rate:.0f} steps/s")
        self.stream.write(line)
        if self.episodes >= self.total or not tty:
            self.stream.write("\n")
        self.stream.flush()

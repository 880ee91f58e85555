"""A one-line progress display on stderr.

On a terminal the line is rewritten in place (carriage return), at most every
``interval`` wall seconds and only when the engine reports a change (trial,
phase, cue), never per cycle. Elsewhere (a log file, a test) one plain line is
written per finished trial every ``every`` trials, so logs stay readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, name: str, total: int, *, stream: TextIO | None = None, interval: float = 0.2,
                 every: int = 10, enabled: bool = True):
        self.name = name
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval
        self.every = max(1, every)
        self.enabled = enabled
        self._last = -1e9
        self._width = 0
        self.w0 = time.monotonic()
        self.trial = 0
        self.block = 0
        self.blocks = 0
        self.condition = ""
        self.phase = ""
        self.done = 0
        self.incomplete = 0

    def line(self, t: float) -> str:
        wall = time.monotonic() - self.w0
        rate = f"{t / wall:.1f}x" if wall > 0 else "-"
        return (f"{self.name}: trial {self.trial}/{self.total} block {self.block}/{self.blocks} "
                f"{self.condition:<16} {self.phase:<14} done {self.done} | t {t:7.1f} s, {rate} real time")

    def update(self, t: float, *, force: bool = False, **state) -> None:
        for k, v in state.items():
            setattr(self, k, v)
        if not (self.enabled and self.tty):
            return
        now = time.monotonic()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        text = self.line(t)
        pad = max(0, self._width - len(text))
        self._width = len(text)
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()

    def trial_done(self, t: float, completed: bool) -> None:
        if completed:
            self.done += 1
        else:
            self.incomplete += 1
        if not self.enabled:
            return
        if self.tty:
            self.update(t, force=True)
        elif completed and (self.done % self.every == 0 or self.trial == self.total):
            self.stream.write(self.line(t) + "\n")
            self.stream.flush()

    def cue(self, name: str) -> None:
        """A cue on a rig without an emulated participant: the terminal bell for a beep."""
        if self.enabled and name == "beep" and self.tty:
            self.stream.write("\a")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()

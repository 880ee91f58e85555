"""What a run tells the person at the rig: exit codes, the start banner and a live status line.

Exit codes are the same for every run command (``hicdev run``, ``hicdev emulate``):

- 0: completed;
- 3: a safety stop (any stop by the safety supervisor: a limit, the E-stop key,
  SIGINT or SIGTERM, a device event); the drives were stopped and disabled;
- 1: a failure outside it: bad input, a bus that cannot be opened, bring-up
  that fails, a crash.
"""

from __future__ import annotations

import signal
import sys
import time
from typing import TextIO

EXIT_COMPLETED = 0
EXIT_FAILURE = 1
EXIT_SAFETY_STOP = 3

EXIT_CODES_HELP = ("Exit status: 0 completed; 3 a safety stop (limits, E-stop key, Ctrl-C or SIGTERM, a device "
                   "event); 1 a failure outside it (bad input, a bus that cannot be opened, bring-up that fails, "
                   "a crash).")

STOP_KEYS = "press e, space or Ctrl-C to stop"


def banner(what: str, cfg, out: str | None, lockstep: bool, seed: int) -> str:
    """The first line of a run: what, on which rig and bus, where it records, how to stop it."""
    rec = f"recording to {out}" if out else "not recording (--no-record)"
    mode = "lockstep" if lockstep else "real time"
    return (f"{what} on {cfg.rig.name} ({cfg.source}), bus {cfg.rig.bus}, {mode}, seed {seed}; {rec}; "
            f"{STOP_KEYS}")


class StatusLine:
    """A live status of an admittance run: control time, force, positions, late cycles.

    On a terminal the line is rewritten in place every ``interval`` wall seconds;
    elsewhere (a log, a test) one plain line is written every ``every`` s of control time.
    Called once per cycle: a clock read and a comparison unless a line is due.
    """

    def __init__(self, session, stream: TextIO | None = None, interval: float = 0.2, every: float = 1.0):
        self.session = session
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval
        self.every = every
        self._next_wall = 0.0
        self._next_t = every
        self._width = 0

    def line(self, t: float) -> str:
        s = self.session
        f1, f2 = s.rig.interaction_force()
        x1, x2 = (a.position for a in s.rig.axes)
        loop = s.loop
        late = loop.stats.late_answers if loop else 0
        skipped = getattr(s.clock, "overruns", 0)
        state = "STOPPED" if s.safety.stopped else "running"
        return (f"t {t:7.2f} s  force {f1:+7.2f} {f2:+7.2f} N  position {x1 * 1e3:+7.1f} {x2 * 1e3:+7.1f} mm  "
                f"late answers {late}, skipped cycles {skipped}  {state}")

    def __call__(self, t: float) -> None:
        if self.tty:
            now = time.monotonic()
            if now < self._next_wall:
                return
            self._next_wall = now + self.interval
            text = self.line(t)
            pad = max(0, self._width - len(text))
            self._width = len(text)
            self.stream.write("\r" + text + " " * pad)
        else:
            if t < self._next_t:
                return
            self._next_t = t + self.every
            self.stream.write(self.line(t) + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()


def serve_until_stopped(emulator, duration: float | None, failure_of) -> tuple[str | None, str | None]:
    """``hicdev emulate``'s wait: until SIGINT or SIGTERM, ``duration`` s, or ``failure_of()`` gives a
    reason; then ``emulator.close()``. Returns (the signal's name or None, the failure or None).

    The handlers are installed explicitly (bash starts a background job with SIGINT ignored, and
    SIGTERM should end the emulator as Ctrl-C does, with its summary) and kept through the close.
    """
    stop: list[str] = []
    old = {sig: signal.signal(sig, lambda signum, frame: stop.append(signal.Signals(signum).name))
           for sig in (signal.SIGINT, signal.SIGTERM)}
    failure = None
    t0 = time.monotonic()
    try:
        while not stop and (duration is None or time.monotonic() - t0 < duration):
            time.sleep(0.05)
            failure = failure_of()
            if failure:
                break
    finally:
        try:
            emulator.close()
        except Exception:  # a bus that went away cannot be shut down cleanly; the caller says why
            pass
        for sig, h in old.items():
            signal.signal(sig, h)
    return (stop[0] if stop else None), failure

"""The Foxglove live view served by a child process, so that publishing never holds the loop's GIL.

Measured with the publisher on a thread of the controller (issue 14), turning
the live view on cost the 1 kHz loop a p99 period error of 342-1006 us instead
of 0-9 us: encoding every sample as JSON and handing it to the server is
Python work that takes the GIL while the controller waits for its deadline.
Here the control thread only pickles each batch (every ``interval`` of control
time, see tee.py) and writes it, without waiting, into a socket pair; a child
process (niced, like the background recorder) holds the real
:class:`~hicdev.live.foxglove.FoxglovePublisher` and does the rest. A full
socket (the child behind) drops the batch, counted, as the tee's queue does.
The child ends when the session closes it or, if the controller dies, when it
reads end-of-file.
"""

from __future__ import annotations

import os
import pickle
import resource
import socket
import subprocess
import sys

from hicdev.live.tee import Batch, LiveOptions

START_TIMEOUT = 30.0
CLOSE_TIMEOUT = 10.0


class LiveProcessError(RuntimeError):
    """The live view's process could not start or went away; the text says why."""


def _pair() -> tuple[socket.socket, socket.socket]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    return a, b


MAX_PACKET = 16 << 20  # a batch of 20 ms is tens of kB


class _Reader:
    """Whole packets from a SOCK_SEQPACKET socket into one reused buffer (no allocation per packet)."""

    def __init__(self, sock: socket.socket, size: int = MAX_PACKET):
        self.sock = sock
        self.buf = bytearray(size)
        self.view = memoryview(self.buf)

    def __call__(self, timeout: float | None):
        """The next message; EOFError when the other side closed; TimeoutError."""
        self.sock.settimeout(timeout)
        n = self.sock.recv_into(self.buf)
        if not n:
            raise EOFError
        return pickle.loads(self.view[:n])


class FoxgloveProcess:
    """The Publisher API of :mod:`hicdev.live.tee` for a Foxglove server in a child process.

    ``direct``: the tee calls :meth:`publish` on the control thread when it
    collects a batch (no publishing thread in this process at all).
    """

    direct = True

    def __init__(self, options: LiveOptions = LiveOptions(), name: str = "hicdev"):
        ours, theirs = _pair()
        self._proc = subprocess.Popen([sys.executable, "-m", "hicdev.live.process", str(theirs.fileno())],
                                      pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL,
                                      start_new_session=True)  # Ctrl-C is the controller's, which closes us
        self.pid = self._proc.pid  # the session places it off the control thread's CPU
        theirs.close()
        self._sock = ours
        # Batches go through a second socket object without a timeout (see hicdev/wire/pair.py: with
        # one, CPython polls before sending, and the poll says "full" at 10 unread packets).
        self._tx = ours.dup()
        self._read = _Reader(ours, 1 << 16)
        self.child_cpu_s = 0.0
        self.closed = False
        try:
            self._send(("start", options.host, options.port, name))
            kind, info = self._reply(START_TIMEOUT)
            if kind != "ok":
                raise LiveProcessError(info)
        except BaseException:
            self._stop()
            raise
        self.host, self.port, self.t0_ns = info["host"], info["port"], info["t0_ns"]

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _send(self, msg) -> None:
        self._sock.settimeout(CLOSE_TIMEOUT)
        try:
            self._sock.send(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError as exc:
            raise LiveProcessError(f"the live view's process is gone ({exc})") from None

    def _reply(self, timeout: float):
        try:
            return self._read(timeout)
        except TimeoutError:
            raise LiveProcessError(f"the live view's process did not answer within {timeout:g} s") from None
        except (EOFError, OSError):
            raise LiveProcessError(f"the live view's process ended unexpectedly (exit {self._proc.poll()})") \
                from None

    def add_channel(self, topic: str, fields: dict[str, str], description: str) -> None:
        self._send(("channel", topic, dict(fields), description))

    def publish(self, batch: Batch) -> bool:
        """Hand the batch over without waiting; False (dropped) if the child is behind."""
        pkt = pickle.dumps((batch.channels, batch.events, batch.frames), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._tx.send(pkt, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return False
        except OSError as exc:
            raise LiveProcessError(f"the live view's process is gone ({exc})") from None
        return True

    def close(self) -> None:
        """Let the child publish what it has, stop its server and exit; wait for it. Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._send(("close",))
            kind, value = self._reply(CLOSE_TIMEOUT)
            if kind == "closed":
                self.child_cpu_s = value
        except LiveProcessError:
            pass
        finally:
            self._stop()

    def _stop(self) -> None:
        self._sock.close()
        getattr(self, "_tx", self._sock).close()
        try:
            self._proc.wait(CLOSE_TIMEOUT)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _serve(sock: socket.socket) -> None:
    from hicdev.live.foxglove import FoxglovePublisher

    read = _Reader(sock)
    try:
        msg = read(None)
    except EOFError:
        return
    _, host, port, name = msg
    try:
        pub = FoxglovePublisher(LiveOptions(host, port), name=name)
    except Exception as exc:
        sock.send(pickle.dumps(("error", f"{type(exc).__name__}: {exc}")))
        return
    sock.send(pickle.dumps(("ok", {"host": pub.host, "port": pub.port, "t0_ns": pub.t0_ns})))
    try:
        while True:
            try:
                msg = read(None)
            except EOFError:
                break  # the controller is gone
            if isinstance(msg, tuple) and len(msg) == 3 and isinstance(msg[0], list):
                pub.publish(Batch(*msg))
            elif msg[0] == "channel":
                pub.add_channel(*msg[1:])
            elif msg[0] == "close":
                break
    finally:
        pub.close()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    try:
        sock.send(pickle.dumps(("closed", ru.ru_utime + ru.ru_stime)))
    except OSError:
        pass


if __name__ == "__main__":
    try:  # below the control loop, as the recorder: the viewer uses idle CPU
        os.nice(10)
    except OSError:
        pass
    _serve(socket.socket(fileno=int(sys.argv[1])))

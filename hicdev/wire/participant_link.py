"""The participant link: a protocol's instructions to an emulated participant in another process.

In one process the experiment engine calls ``participant.instruct(dict)`` on
the emulated arm directly. When the emulator runs in another process
(``hicdev emulate ... --instructions HOST:PORT``) the controller's rig file
names the same address (``[rig] participant_link``) and the engine talks to a
:class:`ParticipantLink` instead: the same ``instruct(dict)``, sent as one JSON
line over a local TCP socket, answered by one JSON line.

Wire format (UTF-8 JSON, one object per line, every request gets one reply):

- ``{"hello": 1, "seed": S}`` -> ``{"ok": true, "participant": NAME, "seed": E}``;
  the controller refuses an emulator whose seed ``E`` is not the session's ``S``
  (its noise would not be the one the recording's metadata names);
- ``{"instruct": {...}}`` -> ``{"ok": true}`` or ``{"ok": false, "error": TEXT}``.

Determinism: the emulator side (:class:`InstructionListener`) only validates an
instruction (the participant's static ``validate``) and appends it to the
simulation's inbox, then acknowledges. The simulation applies the inbox at the
start of its next cycle, before the participant steps. The controller waits for
the acknowledgement before it sends the next SYNC, so an instruction takes
effect at exactly the cycle it would in one process, where ``instruct()`` takes
effect at the participant's next step. Nothing on the listener thread touches
the participant's state.
"""

from __future__ import annotations

import json
import socket
import threading
from collections import deque
from typing import Callable

from hicdev.devices import DeviceError

#: seconds the controller waits for an acknowledgement (a round trip is ~0.1 ms here)
ACK_TIMEOUT = 2.0
CONNECT_TIMEOUT = 2.0
MAX_LINE = 1 << 16


class LinkError(DeviceError):
    """The participant link is refused, silent or broken; the text names the address.

    A DeviceError (not a ValueError): the engine treats a ValueError from
    ``instruct`` as the participant refusing a cue, a dead link is no refusal.
    """


def parse_address(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` -> (host, port); ValueError saying what is wrong."""
    if not isinstance(text, str) or text.count(":") != 1:
        raise ValueError(f"expected HOST:PORT such as 127.0.0.1:47001, got {text!r}")
    host, port_text = text.split(":")
    if not host:
        raise ValueError(f"expected HOST:PORT such as 127.0.0.1:47001, the host is empty in {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"the port of {text!r} is not an integer") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"the port of {text!r} must lie in 1..65535")
    return host, port


def _dumps(obj) -> bytes:
    # numpy scalars and arrays in an instruction travel as plain numbers and lists
    return (json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else repr(o),
                       separators=(",", ":")) + "\n").encode()


def _open(address: str, timeout: float) -> socket.socket:
    sock = socket.create_connection(parse_address(address), timeout=timeout)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


class ParticipantLink:
    """The controller's side: a participant whose ``instruct(dict)`` crosses to another process.

    :meth:`connect` opens the link and greets the emulator; a refused
    connection is a :class:`LinkError` that says how to start the listener.
    :meth:`instruct` returns once the emulator has queued the instruction for
    its next cycle; the emulator's refusal is raised as ValueError with its
    text; a silent or closed emulator is a LinkError, and the link stays broken.
    """

    def __init__(self, address: str, sock: socket.socket, timeout: float = ACK_TIMEOUT):
        self.address = address
        self.timeout = timeout
        self._sock = sock
        self._reader = sock.makefile("rb")
        self._broken: str | None = None
        self.participant = ""  # the emulated participant's class name, from the greeting
        self.emulator_seed: int | None = None

    @classmethod
    def connect(cls, address: str, seed: int, timeout: float = ACK_TIMEOUT,
                connect_timeout: float = CONNECT_TIMEOUT) -> "ParticipantLink":
        try:
            sock = _open(address, connect_timeout)
        except OSError as exc:
            raise LinkError(f"participant link {address}: cannot connect ({exc.strerror or exc}): start the "
                            f"emulator with `hicdev emulate ... --instructions {address}` first") from None
        link = cls(address, sock, timeout)
        link.hello(seed)
        return link

    def hello(self, seed: int) -> None:
        """Greet the emulator; refuse one whose seed is not the session's (closes the link then)."""
        address = self.address
        try:
            reply = self._request({"hello": 1, "seed": int(seed)})
            if not reply.get("ok"):
                raise LinkError(f"participant link {address}: the emulator refused the session: "
                                f"{reply.get('error', reply)}")
            self.participant = str(reply.get("participant", ""))
            self.emulator_seed = reply.get("seed")
            if self.emulator_seed != int(seed):
                raise LinkError(f"participant link {address}: the emulator runs seed {self.emulator_seed}, this "
                                f"session's emulator seed is {int(seed)}: start it with `hicdev emulate ... "
                                f"--seed {int(seed)}` (or run the session with that seed)")
        except BaseException:
            self.close()
            raise

    def instruct(self, instruction: dict) -> None:
        """Tell the emulated participant; returns when it is queued for the emulator's next cycle."""
        reply = self._request({"instruct": instruction})
        if not reply.get("ok"):
            raise ValueError(str(reply.get("error", "the emulator refused the instruction")))

    def _request(self, message: dict) -> dict:
        if self._broken is not None:
            raise LinkError(f"participant link {self.address}: broken earlier: {self._broken}")
        try:
            self._sock.settimeout(self.timeout)
            self._sock.sendall(_dumps(message))
            line = self._reader.readline(MAX_LINE)
            if not line:
                raise ConnectionError("the emulator closed the link")
            return json.loads(line)
        except (OSError, ValueError) as exc:  # socket.timeout is an OSError
            why = (f"no acknowledgement within {self.timeout:g} s" if isinstance(exc, TimeoutError)
                   else f"{type(exc).__name__}: {exc}")
            self._broken = why
            self.close()
            raise LinkError(f"participant link {self.address}: {why}") from None

    def close(self) -> None:
        for thing in (self._reader, self._sock):
            try:
                thing.close()
            except OSError:
                pass


class InstructionListener:
    """The emulator's side: listens on ``address``, checks each instruction and queues it in ``inbox``.

    ``validate(instruction)`` raises ValueError for an instruction the
    participant would refuse (its text goes back to the controller); it must
    touch no state, it runs on this listener thread. ``inbox`` is the
    simulation's deque, drained by the simulation thread at its next cycle.
    One controller at a time; after it disconnects the next may connect.
    ``error`` holds what stopped the listener thread, if anything did.
    """

    def __init__(self, address: str, inbox: deque, validate: Callable[[dict], None] | None,
                 seed: int, participant: str = "", conn: socket.socket | None = None):
        self.address = address
        self.inbox = inbox
        self.validate = validate
        self.seed = int(seed)
        self.participant = participant
        self.received = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._server = None
        if conn is None:
            host, port = parse_address(address)
            try:
                self._server = socket.create_server((host, port))
            except OSError as exc:
                raise LinkError(f"cannot listen for instructions on {address}: {exc.strerror or exc}") from None
            self._server.settimeout(0.2)  # so close() is noticed
        serve = self._serve if conn is None else lambda: self._serve_one(conn)
        self._thread = threading.Thread(target=serve, name="hicdev-participant-link", daemon=True)
        self._thread.start()

    @classmethod
    def on_socket(cls, conn: socket.socket, inbox: deque, validate, seed: int,
                  participant: str = "") -> "InstructionListener":
        """Serve the one controller already connected on ``conn`` (a socket pair to the parent process)."""
        return cls("socket pair", inbox, validate, seed, participant, conn=conn)

    def _serve_one(self, conn: socket.socket) -> None:
        try:
            with conn:
                self._session(conn)
        except BaseException as exc:
            self.error = exc

    def _serve(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    conn, _ = self._server.accept()
                except TimeoutError:
                    continue
                except OSError:
                    if self._stop.is_set():
                        return
                    raise
                with conn:
                    self._session(conn)
        except BaseException as exc:  # reported by whoever watches the emulator
            self.error = exc

    def _session(self, conn: socket.socket) -> None:
        if conn.family in (socket.AF_INET, socket.AF_INET6):
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(0.2)
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return  # the controller went away
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                try:
                    conn.sendall(_dumps(self._answer(line)))
                except OSError:
                    return
            if len(buf) > MAX_LINE:
                try:
                    conn.sendall(_dumps({"ok": False, "error": f"a line longer than {MAX_LINE} bytes"}))
                except OSError:
                    pass
                return

    def _answer(self, line: bytes) -> dict:
        try:
            msg = json.loads(line)
        except ValueError as exc:
            return {"ok": False, "error": f"not a JSON line: {exc}"}
        if not isinstance(msg, dict):
            return {"ok": False, "error": f"expected a JSON object, got {type(msg).__name__}"}
        if "hello" in msg:
            return {"ok": True, "participant": self.participant, "seed": self.seed}
        if "instruct" not in msg:
            return {"ok": False, "error": f"unknown request {sorted(msg)}; expected 'hello' or 'instruct'"}
        instruction = msg["instruct"]
        if not isinstance(instruction, dict):
            return {"ok": False, "error": f"an instruction must be a JSON object, got {instruction!r}"}
        if self.validate is not None:
            try:
                self.validate(instruction)
            except (ValueError, TypeError) as exc:
                return {"ok": False, "error": str(exc)}
        self.inbox.append(instruction)  # deque.append is atomic: the simulation thread pops
        self.received += 1
        return {"ok": True}

    def close(self) -> None:
        self._stop.set()
        if self._server is not None:
            try:
                self._server.close()
            except OSError:
                pass
        self._thread.join(2.0)

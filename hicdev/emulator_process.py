"""An emulated rig in its own process, started and stopped by the controller's session.

The default for real-time sessions on an emulated rig (docs/real-time.md): the
emulators' Python physics run under another interpreter's GIL, so they never
delay the controller's deadline. The child is an ordinary :class:`EmulatedRig`
(any rig's simulation on a bus) whose bus is one end of a socket pair
(hicdev/wire/pair.py); the controller's port holds the other end.

- The participant's instructions: the participant link's protocol
  (hicdev/wire/participant_link.py: hello with the seed, then acknowledged
  instructions) over a second socket pair; :attr:`participant` is the link.
- Inspection: :attr:`sim` is a proxy of the child's simulation (attributes
  read and set, methods called, in wire order with the frames: a request sent
  after a frame is handled after it). The safety tests read the emulated
  drives' true state through it; a real rig has no such thing.
- Life: :meth:`close` stops the child and waits for it (then kills it). A
  controller that dies or is killed closes its end of the pair; the child
  reads end-of-file and exits. The child runs in its own session, so a
  terminal's Ctrl-C reaches only the controller, which stops the rig (the
  emulated drives keep answering during the stop ramp) and then closes us.
"""

from __future__ import annotations

import functools
import gc
import os
import pickle
import resource
import socket
import subprocess
import sys
from typing import Any

from hicdev.devices import DeviceError
from hicdev.emulators.node import NodeGroup, serve_together
from hicdev.wire.pair import PairBus, PeerGone, socket_pair
from hicdev.wire.participant_link import InstructionListener, ParticipantLink

START_TIMEOUT = 30.0   # s for the child to import and power on (a busy 2-core machine)
CLOSE_TIMEOUT = 5.0
REQUEST_TIMEOUT = 10.0


class EmulatorProcessError(DeviceError):
    """The emulator process failed to start, refused a request, or is gone; the text says which."""


def _plain(v) -> bool:
    """Whether a value crosses as a copy; anything else (objects, and mutable containers, whose items
    a caller may set) crosses as a :class:`Remote`."""
    if v is None or isinstance(v, (bool, int, float, complex, str, bytes)):
        return True
    if isinstance(v, tuple):
        return all(_plain(x) for x in v)
    return type(v).__module__ == "numpy" and getattr(v, "ndim", None) == 0  # numpy scalars


class Remote:
    """A proxy of an object in the emulator process, by its path from the rig (attribute names, indices)."""

    __slots__ = ("_proc", "_path")

    def __init__(self, proc: "EmulatorProcess", path: tuple):
        object.__setattr__(self, "_proc", proc)
        object.__setattr__(self, "_path", path)

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return self._proc._get(self._path + (name,))

    def __setattr__(self, name: str, value) -> None:
        self._proc._ask(("set", self._path + (name,), value))

    def __getitem__(self, i: int):
        return self._proc._get(self._path + ((i,),))

    def __setitem__(self, i: int, value) -> None:
        self._proc._ask(("setitem", self._path, i, value))

    def __len__(self) -> int:
        return self._proc._ask(("len", self._path))

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __call__(self, *args, **kwargs):
        return self._proc._value(self._path, self._proc._ask(("call", self._path, args, kwargs)))

    def __repr__(self) -> str:
        return f"<emulator process object {'.'.join(map(str, self._path))}>"


def _resolve(root, path: tuple):
    obj = root
    for step in path:
        obj = obj[step[0]] if isinstance(step, tuple) else getattr(obj, step)
    return obj


class EmulatorProcess:
    """The emulators of ``config`` served by a child process; ``bus`` is the controller's end.

    ``participant`` (a Participant model, pickled to the child) replaces the
    rig file's; ``lockstep``: the child's timers run on simulated time (the
    safety tests use this to run in this mode deterministically). ``own_bus``:
    the child serves on the rig file's bus (one that crosses processes, such as
    socketcan:vcan0) and the pair carries only control messages, answered on
    another thread of the child than the frames (no wire order then).
    """

    def __init__(self, config, *, lockstep: bool = False, participant=None, own_bus: bool = False,
                 start_timeout: float = START_TIMEOUT):
        can_ours, can_theirs = socket_pair()
        link_ours, link_theirs = socket.socketpair()
        fds = [can_theirs.fileno(), link_theirs.fileno()]
        # The JR3 on a CAN channel of its own (jr3.bus): a second pair is that channel.
        jr3 = getattr(config, "jr3", None)  # the wrist rig has none
        sensor = socket_pair() if jr3 is not None and jr3.bus is not None and not own_bus else None
        if sensor is not None:
            fds.append(sensor[1].fileno())
        self._proc = subprocess.Popen([sys.executable, "-m", "hicdev.emulator_process", *map(str, fds)],
                                      pass_fds=fds, stdin=subprocess.DEVNULL, start_new_session=True)
        can_theirs.close()
        link_theirs.close()
        self.pid = self._proc.pid
        self.bus = PairBus(can_ours, "emulator process", on_control=self._notice)
        self.sensor_bus = None
        if sensor is not None:
            sensor[1].close()
            self.sensor_bus = PairBus(sensor[0], "emulator process (JR3 channel)")
        self.participant: ParticipantLink | None = None
        self.ground_truth = None  # no consistent fork of a simulation in another process
        self.in_step = False  # its state never belongs to the controller's cycle (hicdev.coupling_session.truth_of)
        self.error: str | None = None  # what the child reported after start, if anything
        self.child_cpu_s = 0.0
        self.closed = False
        try:
            try:
                start = pickle.dumps(("start", config, participant, lockstep, own_bus))
            except (pickle.PicklingError, AttributeError, TypeError) as exc:
                raise EmulatorProcessError(f"the participant {type(participant).__name__} cannot be sent to the "
                                           f"emulator process ({exc}); run its emulators here "
                                           "(emulator_process=False)") from None
            self.info: dict = self._request(pickle.loads(start), start_timeout)[1]
            if self.info["participant"] is None:  # a rig whose participants take no instructions (the wrist rig)
                link_ours.close()
            else:
                self.participant = ParticipantLink("emulator process", link_ours)
                self.participant.hello(config.emulator.seed)
        except BaseException:
            link_ours.close()
            self.close()
            raise
        self.sim = Remote(self, ("sim",))

    # -- requests ----------------------------------------------------------
    def _notice(self, msg) -> None:
        """A control message nobody waits for: the child's report of a failure."""
        if msg[0] == "error":
            self.error = msg[1]

    def _request(self, msg, timeout: float = REQUEST_TIMEOUT):
        try:
            reply = self.bus.request(msg, timeout)
        except PeerGone:
            raise EmulatorProcessError(f"the emulator process (pid {self.pid}) is gone"
                                       f"{self._exit_text()}") from None
        except TimeoutError:
            raise EmulatorProcessError(f"the emulator process (pid {self.pid}) did not answer within "
                                       f"{timeout:g} s") from None
        if reply[0] == "error":  # its start, or its bus, failed
            self.error = reply[1]
            raise EmulatorProcessError(f"the emulator process (pid {self.pid}) failed: {reply[1]}")
        return reply

    def _exit_text(self) -> str:
        try:
            code = self._proc.wait(1.0)
        except subprocess.TimeoutExpired:
            return ""
        return f" (exit status {code})"

    def _ask(self, msg):
        reply = self._request(msg)
        if reply[0] == "raise":
            kind, text = reply[1], reply[2]
            exc = {"AttributeError": AttributeError, "IndexError": IndexError, "TypeError": TypeError,
                   "ValueError": ValueError, "KeyError": KeyError}.get(kind, EmulatorProcessError)
            raise exc(f"in the emulator process: {text}")
        return reply[1] if reply[0] == "value" else reply

    def _value(self, path: tuple, reply):
        return Remote(self, path) if reply == ("ref",) else reply

    def _get(self, path: tuple):
        return self._value(path, self._ask(("get", path)))

    def freeze_physics(self) -> None:
        """From now on every SYNC is answered by the nodes alone, without the participant and the coupled
        physics (the benchmark's bare responder)."""
        self._ask(("freeze",))

    # -- life --------------------------------------------------------------
    def close(self) -> None:
        """Stop the child and wait for it (kill it after CLOSE_TIMEOUT). Idempotent."""
        if self.closed:
            return
        self.closed = True
        if self.participant is not None:
            self.participant.close()
        try:
            if self._proc.poll() is None:
                reply = self.bus.request(("close",), CLOSE_TIMEOUT)
                if reply[0] == "closed":
                    self.child_cpu_s = reply[1]
        except (PeerGone, TimeoutError, OSError):
            pass
        finally:
            self.bus.shutdown()
            if self.sensor_bus is not None:
                self.sensor_bus.shutdown()
            try:
                self._proc.wait(CLOSE_TIMEOUT)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


# -- the child ------------------------------------------------------------------
class _Server:
    """Answers the controller's control messages on the emulator host's thread, between frames."""

    def __init__(self, emu, bus: PairBus):
        self.emu = emu
        self.bus = bus

    def __call__(self, msg) -> None:
        try:
            reply = self._answer(msg)
        except Exception as exc:
            reply = ("raise", type(exc).__name__, str(exc))
        self.bus.send_control(reply)

    def _answer(self, msg):
        op = msg[0]
        if op == "get":
            v = _resolve(self.emu, msg[1])
            return ("value", v) if _plain(v) else ("ref",)
        if op == "set":
            *head, last = msg[1]
            setattr(_resolve(self.emu, tuple(head)), last, msg[2])
            return ("value", None)
        if op == "setitem":
            _resolve(self.emu, msg[1])[msg[2]] = msg[3]
            return ("value", None)
        if op == "len":
            return ("value", len(_resolve(self.emu, msg[1])))
        if op == "call":
            v = _resolve(self.emu, msg[1])(*msg[2], **msg[3])
            return ("value", v) if _plain(v) else ("ref",)
        if op == "freeze":
            _freeze(self.emu.sim)
            return ("value", None)
        if op == "close":
            self.emu.host._stop.set()
            ru = resource.getrusage(resource.RUSAGE_SELF)
            return ("closed", ru.ru_utime + ru.ru_stime)
        raise ValueError(f"unknown request {op!r}")


def _freeze(sim) -> None:
    """Every SYNC from now on: each node runs its own timers and filters, publishes and latches, as
    independent nodes (no participant model, no coupled rig physics, no hand force): the lightest
    answer the drivers still accept (the JR3's sample counter must advance, so nodes still advance).
    The SYNC cycle stays the simulation's own (NodeGroup.on_sync); only its coupled advance goes."""
    sim.advance = functools.partial(NodeGroup.advance, sim)


def _child(can_fd: int, link_fd: int, sensor_fd: int | None = None) -> int:
    bus = PairBus(socket.socket(fileno=can_fd), "controller")
    sensor_bus = None if sensor_fd is None else PairBus(socket.socket(fileno=sensor_fd), "controller (JR3 channel)")
    link = socket.socket(fileno=link_fd)
    try:
        op, config, participant, lockstep, own_bus = bus.wait_control(None)
    except (PeerGone, ValueError):
        return 0
    try:
        emu = _emulated_rig(config, bus, sensor_bus, lockstep, participant, own_bus)
    except Exception as exc:
        bus.send_control(("error", f"{type(exc).__name__}: {exc}"))
        return 1
    # Everything built so far (the rig's nodes, object dictionaries, models, the imported modules) lives
    # as long as the process: out of the collector with it. Measured (a chapter-4 protocol in real time,
    # the arm's reach plans allocating): a full collection walking that heap held the serving thread for
    # 54 ms, and 50 cycles without an answer stop the session. The controller's loop does the same.
    gc.collect()
    gc.freeze()
    p = getattr(emu.sim, "participant", None)
    listener = None
    if p is not None:  # the linear axes' participant takes a protocol's instructions over the link
        listener = InstructionListener.on_socket(link, emu.sim.inbox, getattr(p, "validate", None),
                                                 seed=config.emulator.seed, participant=type(p).__name__)
    else:
        link.close()
    bus.on_control = _Server(emu, bus)
    bus.send_control(("ready", {"pid": os.getpid(), "participant": None if p is None else type(p).__name__,
                                "gc_frozen": gc.get_freeze_count()}))
    if own_bus:
        _serve_control(emu, bus)
        error = emu.host.error
    else:
        error = _serve(emu)  # until "close", or end-of-file: the controller is gone
    if error is not None and not isinstance(error, PeerGone):
        try:
            bus.send_control(("error", f"{type(error).__name__}: {error}"))
        except Exception:
            pass
    if listener is not None:
        listener.close()
    emu.close()
    return 0


def _emulated_rig(config, bus, sensor_bus, lockstep: bool, participant, own_bus: bool):
    """The rig file's emulators: the linear axes (EmulatedRig) or the wrist dyad (EmulatedWristDyad)."""
    from hicdev.config import WristDyadConfig

    if isinstance(config, WristDyadConfig):
        from hicdev.wrist_rig import EmulatedWristDyad

        return EmulatedWristDyad(config, lockstep=lockstep, participants=participant, start_thread=own_bus,
                                 bus=None if own_bus else bus)
    from hicdev.rig import EmulatedRig

    if own_bus:
        return EmulatedRig(config, lockstep=lockstep, participant=participant)
    return EmulatedRig(config, bus=bus, sensor_bus=sensor_bus, lockstep=lockstep, participant=participant,
                       start_thread=False)


def _serve(emu) -> BaseException | None:
    """Serve the rig's channels on this thread: the drives' pair, and the JR3's pair if it has one.

    One thread for both, by ``select`` (hicdev.emulators.node.serve_together):
    two threads handed the GIL to each other for every SYNC and did not keep
    up at 2 kHz. A channel behind a fault plan (not a plain pair) gets its own
    thread as before.
    """
    sensor_host = getattr(emu, "sensor_host", None)  # the wrist rig has one channel
    hosts = [h for h in (emu.host, sensor_host) if h is not None]
    if all(isinstance(h.bus, PairBus) for h in hosts):
        failed = serve_together(hosts, emu.host._stop)
        return None if failed is None else failed.error
    if sensor_host is not None:
        sensor_host.start()
    emu.host.serve_forever()
    return emu.host.error


def _serve_control(emu, bus: PairBus) -> None:
    """The emulators serve their own bus on a thread; here, the control messages until close or EOF."""
    server = bus.on_control
    while not emu.host._stop.is_set() and emu.host.error is None:
        try:
            msg = bus.wait_control(0.2)
        except TimeoutError:
            continue
        except PeerGone:
            return
        server(msg)


if __name__ == "__main__":
    # The emulated devices answer first, as hardware does: where allowed (root), SCHED_FIFO at the
    # lowest priority (above every ordinary process, below a controller run with --fifo; the kernel's
    # RT throttling keeps 5 % of each core for the rest), else a better nice value, else as is. A
    # starved emulator answers a burst of SYNCs at once, and a driver then sees a false speed.
    # Without root: a short fair slice (hicdev/scheduling.py), so a SYNC wakes it at once.
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (AttributeError, OSError):
        try:
            os.nice(-5)
        except OSError:
            pass
        from hicdev.scheduling import short_slice

        short_slice()
    sys.exit(_child(*map(int, sys.argv[1:4])))

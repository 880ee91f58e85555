"""OpenBCI Cyton over a serial port: the driver side of the EMG link.

Wire facts (sources in docs/emg.md): 115200 baud 8-N-1; ``v`` soft reset,
answered by a banner ending ``$$$``; ``d`` default channel settings; ``x`` ..
``X`` one channel's settings (gain); ``b`` start, ``s`` stop streaming; 250 Hz of
33-byte packets: 0xA0, sample counter (0 after ``b``, wraps at 256), 8 x 24-bit
big-endian two's complement, 6 aux bytes, footer 0xC0..0xC6. A count is
``4.5 V / (2^23 - 1) / gain`` (the ADS1299's reference over its full scale).

The format has no checksum. What can be checked is the header, the footer and
the counter: :class:`PacketParser` resynchronises on them after corrupt,
missing or extra bytes, and counter jumps are reported as gaps. A corrupt data
byte inside an intact frame cannot be seen by anyone, BrainFlow included.
"""

from __future__ import annotations

import collections
import select
import threading
import time
from dataclasses import dataclass

import numpy as np
import serial

from hicdev.devices import DeviceError, DeviceEvent, EmgBlock, EventSink
from hicdev.wire.serial_port import SerialPortError, open_serial

BAUD = 115200
RATE_HZ = 250.0
CHANNELS = 8
PACKET_LEN = 33
HEADER = 0xA0
FOOTERS = range(0xC0, 0xC7)
VREF = 4.5  # V, ADS1299 reference on the Cyton
FULL_SCALE = 2**23 - 1
GAINS = (1, 2, 4, 6, 8, 12, 24)  # the x-command's gain code is the index
DEFAULT_GAIN = 24
EOT = b"$$$"
COUNT_MIN, COUNT_MAX = -(2**23), 2**23 - 1
# a hunting parser believes a lone frame at once only if its counter lies this close after the last good one
_COUNTER_TRUST = 8


def uv_per_count(gain: int) -> float:
    """Microvolts per ADC count at this programmable gain."""
    if gain not in GAINS:
        raise ValueError(f"Cyton gain must be one of {GAINS}, got {gain!r}")
    return VREF / FULL_SCALE / gain * 1e6


def decode_counts(payload: bytes | np.ndarray) -> np.ndarray:
    """(n, 24) bytes of channel data -> (n, 8) int32 counts (24-bit big-endian two's complement)."""
    raw = np.frombuffer(bytes(payload), dtype=np.uint8).reshape(-1, CHANNELS, 3).astype(np.int32)
    value = (raw[..., 0] << 16) | (raw[..., 1] << 8) | raw[..., 2]
    return np.where(value >= 2**23, value - 2**24, value).astype(np.int32)


@dataclass(frozen=True)
class Packet:
    counter: int
    counts: np.ndarray  # (8,) int32
    aux: bytes          # 6 bytes
    footer: int


class PacketParser:
    """Bytes in, whole packets out; keeps the bytes of a frame that is not complete yet.

    In step (the last frame was good and the next byte is a header) a frame is
    taken when its footer is right. Out of step (after a bad frame or stray
    bytes) a candidate frame is believed when its counter follows the last
    good one closely, or when the next frame is also well-formed; otherwise the
    hunt moves on by one byte. ``skipped`` counts bytes that were not part of a
    taken frame.
    """

    def __init__(self):
        self._buf = bytearray()
        self._in_step = True  # the stream starts on a frame boundary; if not, the first check fails
        self.last_counter: int | None = None
        self.skipped = 0
        self.resyncs = 0

    def feed(self, data: bytes) -> list[Packet]:
        self._buf += data
        out: list[bytes] = []  # the frames taken, decoded together at the end (one numpy call per feed)
        buf = self._buf
        i = 0
        while True:
            if not self._in_step:
                j = buf.find(HEADER, i)
                if j < 0:
                    j = len(buf)
                self.skipped += j - i
                i = j
            if len(buf) - i < PACKET_LEN:
                break
            if buf[i] == HEADER and buf[i + 32] in FOOTERS:
                verdict = True if self._in_step else self._verdict(buf, i)
                if verdict is None:
                    break  # a candidate the next frame must confirm: wait for its bytes
                if verdict:
                    out.append(self._frame(buf, i))
                    i += PACKET_LEN
                    self._in_step = True
                    continue
            if self._in_step:
                self.resyncs += 1
            self._in_step = False
            self.skipped += 1
            i += 1
        del buf[:i]
        return _packets(out)

    def flush(self) -> list[Packet]:
        """At the end of the stream: a lone well-formed frame waiting for confirmation is taken."""
        buf = self._buf
        if len(buf) >= PACKET_LEN and buf[0] == HEADER and buf[32] in FOOTERS:
            frame = self._frame(buf, 0)
            del buf[:PACKET_LEN]
            return _packets([frame])
        return []

    def _verdict(self, buf: bytearray, i: int) -> bool | None:
        """Out of step: True to take the frame at i, False to hunt on, None to wait for more bytes."""
        if self.last_counter is not None and (buf[i + 1] - self.last_counter - 1) % 256 < _COUNTER_TRUST:
            return True
        k = i + PACKET_LEN
        if len(buf) - k < PACKET_LEN:
            return None
        return buf[k] == HEADER and buf[k + 32] in FOOTERS

    def _frame(self, buf: bytearray, i: int) -> bytes:
        frame = bytes(buf[i:i + PACKET_LEN])
        self.last_counter = frame[1]
        return frame


def _packets(frames: list[bytes]) -> list[Packet]:
    """Whole frames -> packets, their channel data decoded in one call."""
    if not frames:
        return []
    counts = decode_counts(b"".join([f[2:26] for f in frames]))
    return [Packet(f[1], c, f[26:32], f[32]) for f, c in zip(frames, counts)]


class _Sequencer:
    """Counter byte -> running sample index, with gaps reported.

    A counter that jumps is held until the next packet: if that one continues
    the old sequence, the held counter byte was corrupt (no gap); otherwise the
    jump was real and is reported as lost samples.
    """

    def __init__(self):
        self.index = -1
        self.counter: int | None = None
        self.held: Packet | None = None

    def push(self, p: Packet) -> list[tuple[int, Packet, int]]:
        """(index, packet, samples lost just before it) for packets whose index is now known."""
        if self.counter is None:
            return [self._take(p, 0)]
        jump = (p.counter - self.counter - 1) % 256
        if self.held is not None:
            held, self.held = self.held, None
            if (p.counter - self.counter - 2) % 256 == 0:  # the held byte was corrupt
                return [self._take(held, 0, p.counter - 1), self._take(p, 0)]
            first = self._take(held, (held.counter - self.counter - 1) % 256)
            return [first] + self.push(p)
        if jump == 0:
            return [self._take(p, 0)]
        self.held = p
        return []

    def flush(self) -> list[tuple[int, Packet, int]]:
        if self.held is None:
            return []
        held, self.held = self.held, None
        return [self._take(held, (held.counter - self.counter - 1) % 256)]

    def _take(self, p: Packet, lost: int, counter: int | None = None):
        self.index += 1 + lost
        self.counter = (p.counter if counter is None else counter) % 256
        return self.index, p, lost


class CytonBoard:
    """An OpenBCI Cyton (8 channels, 250 Hz) on a serial port; an :class:`~hicdev.devices.EmgSource`.

    A reader thread takes the bytes off the port as they come (the OS buffer of
    a USB serial port holds well under a second of stream) and parses them;
    :meth:`read` hands over what it parsed. Faults of the link (no bytes,
    bytes that never frame, a port that closes) are :class:`DeviceEvent` s to
    ``on_event`` and in :attr:`events`; they never raise out of :meth:`read`,
    and samples parsed before them are still read.

    ``clock`` stamps arrivals, events and the stall watch (default the monotonic
    wall clock; a lockstep session gives its control time, so that a pause of
    the host is no stall). ``supervise_in_reader=False`` leaves the stall watch
    to the caller's :meth:`supervise` (deterministic in lockstep).
    ``reader_thread=False`` takes the bytes off the port on the caller's thread,
    in :meth:`wait_stream_bytes` (lockstep: the caller knows how many bytes the
    emulator wrote, and waking a reader thread for them cost more than reading).
    """

    def __init__(self, port: str, name: str = "emg", channels: tuple[str, ...] | None = None,
                 gains: tuple[int, ...] = (DEFAULT_GAIN,) * CHANNELS, on_event: EventSink | None = None,
                 stall_timeout: float = 0.5, reply_timeout: float = 3.0, baudrate: int = BAUD,
                 clock=time.monotonic, supervise_in_reader: bool = True, reader_thread: bool = True,
                 bipolar: tuple[int, ...] = ()):
        if len(gains) != CHANNELS:
            raise ValueError(f"{name}: {CHANNELS} gains needed, got {len(gains)}")
        for g in gains:
            uv_per_count(g)
        self.name = name
        self.port = port
        self._labels = tuple(channels) if channels else tuple(f"ch{i + 1}" for i in range(CHANNELS))
        if len(self._labels) != CHANNELS:
            raise ValueError(f"{name}: {CHANNELS} channel labels needed, got {len(self._labels)}")
        self.gains = tuple(gains)
        if not all(0 <= ch < CHANNELS for ch in bipolar):
            raise ValueError(f"{name}: bipolar channels must be 0..{CHANNELS - 1}, got {list(bipolar)}")
        self.bipolar = frozenset(bipolar)  # electrode pairs on N and P: SRB2 open (channel_command)
        self._scale = np.array([uv_per_count(g) for g in gains])
        self.on_event = on_event
        self.stall_timeout = stall_timeout
        self.reply_timeout = reply_timeout
        self.baudrate = baudrate
        self.clock = clock
        self.supervise_in_reader = supervise_in_reader
        self.reader_thread = reader_thread
        self.stream_bytes = 0  # bytes taken off the port and parsed since start()
        self._last_byte = self._last_frame = 0.0
        self._reported: str | None = None
        self.events: list[DeviceEvent] = []
        self.banner = ""
        self.lost = 0
        self._ser: serial.Serial | None = None
        self._parser = PacketParser()
        self._seq = _Sequencer()
        self._queue: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._parse_lock = threading.RLock()  # the reader parses; supervise() may flush from another thread
        self._thread: threading.Thread | None = None
        self._running = False
        self._alive = False
        self._saturated: set[int] = set()

    # -- lifecycle -------------------------------------------------------------------------------
    def open(self) -> str:
        """Open the port, soft-reset the board, restore default channels, set the gains; the banner."""
        try:
            self._ser = open_serial(self.port, self.baudrate)
        except SerialPortError as exc:
            raise DeviceError(f"{self.name}: {exc}") from None
        self._alive = True
        try:
            self._ser.reset_input_buffer()
            self._ser.write(b"s")  # a board left streaming by an earlier session stops first
            self._drain_quiet(0.05)
        except (OSError, serial.SerialException) as exc:
            self._alive = False
            raise DeviceError(f"{self.name}: port {self.port} failed before the soft reset: {exc}") from None
        self.banner = self._command(b"v", "soft reset")
        self._command(b"d", "default channel settings")
        for ch, gain in enumerate(self.gains):
            bipolar = ch in self.bipolar
            if gain != DEFAULT_GAIN or bipolar:
                self._command(channel_command(ch, gain, srb2=not bipolar),
                              f"channel {ch + 1} gain {gain}{', bipolar (SRB2 open)' if bipolar else ''}")
        return self.banner

    def start(self) -> None:
        if self._ser is None:
            raise DeviceError(f"{self.name}: start() before open()")
        self._parser = PacketParser()
        self._seq = _Sequencer()
        self._running = True
        self.stream_bytes = 0
        self._last_byte = self._last_frame = self.clock()
        self._reported = None
        self._write(b"b")
        if self.reader_thread:
            self._thread = threading.Thread(target=self._reader, name=f"{self.name}-reader", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._halt_reader()
        if self._alive:
            self._write(b"s")

    def close(self) -> None:
        self._halt_reader()
        if self._ser is not None:
            try:
                if self._alive:
                    self._ser.write(b"s")
                self._ser.close()
            except (OSError, serial.SerialException):
                pass
        self._alive = False

    # -- EmgSource ---------------------------------------------------------------------------------
    @property
    def rate(self) -> float:
        return RATE_HZ

    @property
    def channels(self) -> tuple[str, ...]:
        return self._labels

    @property
    def alive(self) -> bool:
        return self._alive

    def read(self, min_samples: int = 0, timeout: float = 1.0) -> EmgBlock:
        """Every sample parsed since the last read; waits up to ``timeout`` for ``min_samples``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self._queue) < min_samples and self._running:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            rows = list(self._queue)
            self._queue.clear()
        if not rows:
            return EmgBlock(np.zeros(0, np.int64), np.zeros((0, CHANNELS)), np.zeros(0))
        index = np.array([r[0] for r in rows], dtype=np.int64)
        counts = np.array([r[1] for r in rows], dtype=np.int64)
        return EmgBlock(index, counts * self._scale, np.array([r[2] for r in rows]))

    def wait_stream_bytes(self, n: int, timeout: float) -> bool:
        """Wait up to ``timeout`` s until ``n`` bytes of the stream are parsed (lockstep: all the emulator
        wrote); False if the reader stopped or the time ran out first."""
        deadline = time.monotonic() + timeout
        if not self.reader_thread:
            while self.stream_bytes < n and self._running and time.monotonic() < deadline:
                self._pump()
            if self._running and select.select([self._ser.fileno()], [], [], 0)[0]:
                self._pump()  # more than expected, or a hang-up: a closed port is found now, not as a stall
            return self.stream_bytes >= n
        with self._cond:
            while self.stream_bytes < n and self._running:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return self.stream_bytes >= n

    def supervise(self, now: float | None = None) -> None:
        """The stall watch: a critical event once no byte, or no valid packet, came for ``stall_timeout``."""
        if not self._running:
            return
        now = self.clock() if now is None else now
        quiet, unframed = now - self._last_byte, now - self._last_frame
        if quiet > self.stall_timeout and self._reported != "stalled":
            self._reported = "stalled"
            self._flush_held(now)
            self._event("stalled", f"no byte on {self.port} for {quiet:.2f} s while streaming")
        elif unframed > self.stall_timeout >= quiet and self._reported != "garbled":
            self._reported = "garbled"
            self._event("garbled", f"bytes on {self.port} but no valid packet for {unframed:.2f} s "
                        f"({self._parser.skipped} bytes skipped): wrong baud rate or framing? "
                        f"(the Cyton talks {BAUD} 8-N-1)")

    # -- internals ---------------------------------------------------------------------------------
    def _reader(self) -> None:
        while self._running and self._pump():
            pass
        with self._cond:
            self._cond.notify_all()

    def _pump(self) -> bool:
        """Take what the port has (waiting up to the port's timeout for a first byte), parse, queue,
        supervise. False once the port is gone."""
        ser = self._ser
        try:
            n = ser.in_waiting
            data = ser.read(n) if n else ser.read(1)
            if len(data) == 1:
                data += ser.read(ser.in_waiting)
        except (OSError, serial.SerialException, TypeError, AttributeError, ValueError) as exc:
            self._end("port_closed", f"port {self.port} closed or vanished: {exc}")
            return False
        now = self.clock()
        if data:
            self._last_byte = now
            with self._parse_lock:
                rows = self._parse(data, now)
            if rows:
                self._last_frame = now
                self._reported = None
            with self._cond:
                self._queue.extend(rows)
                self.stream_bytes += len(data)
                self._cond.notify_all()
        if self.supervise_in_reader:
            self.supervise(now)
        return True

    def _parse(self, data: bytes, now: float) -> list[tuple[int, np.ndarray, float]]:
        skipped, resyncs = self._parser.skipped, self._parser.resyncs
        rows = []
        for p in self._parser.feed(data):
            for index, packet, lost in self._seq.push(p):
                rows.append(self._row(index, packet, lost, now))
        if self._parser.resyncs > resyncs:
            self._event("resync", f"resynchronised after {self._parser.skipped - skipped} bytes out of frame",
                        critical=False, skipped=self._parser.skipped - skipped)
        return rows

    def _row(self, index: int, packet: Packet, lost: int, now: float):
        if lost:
            self.lost += lost
            self._event("sample_gap", f"{lost} sample(s) lost before sample {index} (counter {packet.counter})",
                        critical=False, lost=lost, index=index)
        counts = packet.counts.tolist()  # eight ints: Python compares them faster than numpy
        if self._saturated or max(counts) >= COUNT_MAX or min(counts) <= COUNT_MIN:
            rails = {ch for ch, c in enumerate(counts) if c >= COUNT_MAX or c <= COUNT_MIN}
            for ch in sorted(rails - self._saturated):
                self._event("saturation", f"channel {ch + 1} ({self._labels[ch]}) at the ADC rail from sample "
                            f"{index}", critical=False, channel=ch, index=index)
            self._saturated = rails
        return index, packet.counts, now

    def _flush_held(self, now: float) -> None:
        with self._parse_lock:
            self._flush_held_locked(now)

    def _flush_held_locked(self, now: float) -> None:
        rows = [self._row(i, p, lost, now) for q in self._parser.flush() for i, p, lost in self._seq.push(q)]
        rows += [self._row(i, p, lost, now) for i, p, lost in self._seq.flush()]
        if rows:
            with self._cond:
                self._queue.extend(rows)
                self._cond.notify_all()

    def _halt_reader(self) -> None:
        self._running = False
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        self._flush_held(self.clock())

    def _end(self, kind: str, message: str) -> None:
        self._alive = False
        self._running = False
        self._flush_held(self.clock())
        self._event(kind, message)

    def _event(self, kind: str, message: str, critical: bool = True, **data) -> None:
        ev = DeviceEvent(self.name, kind, f"{self.name}: {message}", self.clock(), data, critical)
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def _write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
        except (OSError, serial.SerialException) as exc:
            self._end("port_closed", f"port {self.port} closed or vanished on write: {exc}")

    def _drain_quiet(self, quiet: float) -> None:
        """Read and drop bytes until the line has been quiet for ``quiet`` seconds."""
        end = time.monotonic() + self.reply_timeout
        old = self._ser.timeout
        self._ser.timeout = quiet
        try:
            while time.monotonic() < end and self._ser.read(4096):
                pass
        finally:
            self._ser.timeout = old

    def _command(self, cmd: bytes, what: str) -> str:
        """Send a command the board answers with text ending in ``$$$``; the text."""
        try:
            self._ser.write(cmd)
            got = bytearray()
            end = time.monotonic() + self.reply_timeout
            while not got.endswith(EOT) and time.monotonic() < end:
                got += self._ser.read(max(1, self._ser.in_waiting))
        except (OSError, serial.SerialException) as exc:
            self._alive = False
            raise DeviceError(f"{self.name}: port {self.port} failed during {what}: {exc}") from None
        if not got.endswith(EOT):
            raise DeviceError(
                f"{self.name}: no reply ending in '$$$' to {cmd!r} ({what}) within {self.reply_timeout:g} s on "
                f"{self.port} ({len(got)} bytes: {bytes(got[:40])!r}); is a Cyton there at {BAUD} 8-N-1?")
        text = got[:-len(EOT)].decode("ascii", "replace")
        if "Device failed to poll Host" in text:  # the dongle's reply when no board polls it (OpenBCI_Radios)
            raise DeviceError(
                f"{self.name}: the dongle on {self.port} answered {cmd!r} ({what}) but no board is heard: switch "
                f"the Cyton on (switch at PC) and check it is on the dongle's radio channel ({text.strip()!r})")
        if text.startswith("Failure"):
            raise DeviceError(f"{self.name}: the board refused {cmd!r} ({what}): {text.strip()}")
        return text


def channel_command(channel: int, gain: int, srb2: bool = True) -> bytes:
    """``x`` CHANNEL POWER GAIN INPUT BIAS SRB2 SRB1 ``X``: channel on, this gain, normal input,
    in the bias, SRB1 open, SRB2 as given (the Cyton's defaults but for the gain and SRB2).

    SRB2 closed joins the channel's P input to the SRB2 pin (firmware doc of
    ``channelSettingsSetForChannel``): the reference of a referential montage.
    A bipolar channel (an electrode pair on its N and P pins) needs it open, or
    the P electrodes of all such channels are joined on that pin."""
    if not 0 <= channel < CHANNELS:
        raise ValueError(f"Cyton channel must be 0..{CHANNELS - 1}, got {channel}")
    uv_per_count(gain)
    return f"x{channel + 1}0{GAINS.index(gain)}01{int(srb2)}0X".encode()

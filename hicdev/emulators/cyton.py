"""An OpenBCI Cyton board on a pseudo-terminal, streaming surface EMG from a participant's activations.

The board end of the serial link: it answers ``v`` (soft reset: banner ending
``$$$``), ``d`` (default channel settings), ``x...X`` (one channel's settings,
of which the gain matters here), ``b`` (start: the counter restarts at 0) and
``s`` (stop), and streams 33-byte packets at 250 Hz (sources in docs/emg.md;
this module encodes them itself and shares no code with the driver). The
signal comes from :class:`hicdev.models.emg.SurfaceEmgModel`; the ADC clips
at its 24-bit range, as the ADS1299 does.

Time: in lockstep (``lockstep=True``) sample k of a stream started at
simulated time t_b belongs to t_b + (k + 1) / 250 and :meth:`advance` writes
exactly the samples up to its argument; in real time the same holds on the
monotonic wall clock (with an optional crystal error ``drift_ppm``) and bytes
never leave faster than the line's 115200 baud carry them.

The link: the emulator keeps the pty's slave open and reads its termios. If
the client's settings are not 115200 8-N-1, bytes in both directions go
through :func:`hicdev.emulators.uart.transmit`, as a real UART pair would
garble them. Wire faults (seeded): dropped, corrupted and extra bytes, a
stall (the board samples on, nothing is sent) and :meth:`close` (the port
vanishes).
"""

from __future__ import annotations

import errno
import math
import os
import select
import termios
import threading
import time
from dataclasses import dataclass

import numpy as np

from hicdev.emulators.uart import LineSettings, transmit
from hicdev.models.emg import ActivationSource, EmgModelConfig, SurfaceEmgModel

# The board's side of the wire (OpenBCI_32bit_Library.cpp, docs.openbci.com Cyton data format).
BOARD_LINE = LineSettings(115200, 8, "N", 1)
RATE_HZ = 250
HEADER, FOOTER = 0xA0, 0xC0
VREF_UV = 4.5e6
FULL_SCALE = 8388607          # 2^23 - 1
GAIN_CODES = (1, 2, 4, 6, 8, 12, 24)
BANNER = (b"OpenBCI V3 8-16 channel\n"
          b"On Board ADS1299 Device ID: 0x3E\n"
          b"LIS3DH Device ID: 0x33\n"
          b"Firmware: v3.1.2\n$$$")
# boardReset() (OpenBCI_Cyton_Library@24e1c42, OpenBCI_32bit_Library.cpp boardReset): initialize(), whose
# initialize_ads() waits about 0.35 s without a Daisy (delays of 50, 40, 10, 40 and 10 ms and resetADS()'s
# 100 ms, twice), then delay(500), then the banner: about 0.85 s; 0.9 s here.
RESET_DELAY_S = 0.9
# The dongle (OpenBCI_Radios@389a831, OpenBCI_Radios.cpp printValidatedCommsTimeout, RadioHost32bit.ino):
# when the board has not polled it for 270 ms (OPENBCI_TIMEOUT_COMMS_MS), it answers what the PC sends with
COMMS_DOWN = b"Failure: Communications timeout - Device failed to poll Host$$$"
# checkMultiCharCmdTimer (OpenBCI_32bit_Library.cpp; MULTI_CHAR_COMMAND_TIMEOUT_MS in _Definitions.h)
MULTI_CHAR_TIMEOUT_S = 1.0
MULTI_CHAR_TIMEOUT = b"Timeout processing multi byte message - please send all commands at once as of v2$$$"


def encode_packet(counter: int, counts: np.ndarray, footer: int = FOOTER, aux: bytes = bytes(6)) -> bytes:
    """One 33-byte stream packet."""
    return encode_packets([counter], np.asarray(counts)[None, :], footer, aux)[0]


def encode_packets(counters, counts: np.ndarray, footer: int = FOOTER, aux: bytes = bytes(6)) -> list[bytes]:
    """Stream packets of (n, 8) counts, their channel data encoded in one numpy call."""
    c = np.asarray(counts, dtype=np.int64) & 0xFFFFFF
    data = np.stack([(c >> 16) & 0xFF, (c >> 8) & 0xFF, c & 0xFF], axis=-1).astype(np.uint8).tobytes()
    tail = aux + bytes([footer])
    return [bytes([HEADER, int(k) & 0xFF]) + data[24 * j:24 * j + 24] + tail for j, k in enumerate(counters)]


def quantize(uv: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """Electrode microvolts -> ADC counts at these gains, clipped to the 24-bit range."""
    counts = np.rint(np.asarray(uv) * np.asarray(gains) * FULL_SCALE / VREF_UV)
    return np.clip(counts, -FULL_SCALE - 1, FULL_SCALE).astype(np.int64)


@dataclass
class WireFaults:
    """Per-byte probabilities of a drop and a corruption (a raw serial line); per-packet probabilities of stray
    bytes and of a whole packet lost on the radio."""

    drop: float = 0.0
    corrupt: float = 0.0
    extra: float = 0.0
    stall: bool = False
    # Per-packet probability that the radio loses a whole packet: through the dongle the board's radio
    # forwards only packets that framed and the dongle writes each one whole (OpenBCI_Radios@389a831).
    packet_loss: float = 0.0


class CytonEmulator:
    def __init__(self, activation: ActivationSource, seed: int = 0, lockstep: bool = False,
                 link: str | None = None, model: EmgModelConfig | None = None, drift_ppm: float = 0.0,
                 faults: WireFaults | None = None, record: bool = False, reset_delay: float | None = None,
                 board_on: bool = True):
        self.activation = activation
        self.board_on = board_on  # False: the dongle alone (the board off, or on another radio channel)
        self.lockstep = lockstep
        self.model = SurfaceEmgModel(model or EmgModelConfig(fs=RATE_HZ), seed)
        self.faults = faults or WireFaults()
        self._wire_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
        self.period = 1.0 / (RATE_HZ * (1.0 + drift_ppm * 1e-6))
        self.reset_delay = (0.0 if lockstep else RESET_DELAY_S) if reset_delay is None else reset_delay
        self.record = record
        self._hist: list[tuple] = []
        self.gains = np.full(8, 24)
        self.srb2 = np.full(8, True)  # each channel's P input joined to the SRB2 pin (the default)
        self.streaming = False
        self.counter = 0
        self.sent = 0                # samples generated since the stream started
        self.stream_bytes = 0        # stream bytes written to the pty since the stream started
        self.t_start = 0.0           # time of the stream start (simulated or monotonic)
        self._t = 0.0                # lockstep: the last advanced time
        self._origin = time.monotonic()
        self._cmd = bytearray()
        self._cmd_deadline = 0.0      # a multi-character command not finished by then is dropped
        self._line_free = 0.0
        self._lock = threading.RLock()
        self._closed = threading.Event()
        self._wake = threading.Event()
        self.error: BaseException | None = None
        self._master, self._slave = os.openpty()
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.link = None
        if link:
            if os.path.islink(link):
                os.unlink(link)
            os.symlink(self.path, link)
            self.link = link
        self._threads = [threading.Thread(target=self._guard(self._serve_commands), daemon=True,
                                          name="cyton-commands")]
        if not lockstep:
            self._threads.append(threading.Thread(target=self._guard(self._stream_real_time), daemon=True,
                                                  name="cyton-stream"))
        for th in self._threads:
            th.start()

    # -- public ----------------------------------------------------------------------------------
    def advance(self, t: float) -> int:
        """Lockstep: take the commands that have arrived, then send the samples due up to time t."""
        if not self.lockstep:
            raise RuntimeError("advance() drives a lockstep emulator; this one runs on the wall clock")
        with self._lock:
            self._take_commands(block=0.0)
            self._t = t
            if not self.streaming:
                return 0
            due = math.floor(round((t - self.t_start) / self.period, 9))
            return self._emit(due - self.sent)

    def now(self) -> float:
        """The emulator's time: the last advanced time in lockstep, monotonic seconds since it was made else
        (the times its activation source is asked for)."""
        return self._t if self.lockstep else time.monotonic() - self._origin

    def set_electrode_fault(self, kind: str, channel: int, on: bool = True) -> None:
        with self._lock:
            self.model.set_fault(kind, channel, on)

    def history(self) -> dict[str, np.ndarray]:
        """What was generated since the stream started (``record=True``): per sample its index, time
        (simulated, or monotonic in real time), counter, electrode uV, ADC counts, gains, and whether
        the wire damaged or withheld it."""
        with self._lock:
            rows = list(self._hist)
        if not rows:
            return {"index": np.zeros(0, int), "time": np.zeros(0), "counter": np.zeros(0, int), "uv": np.zeros((0, 8)),
                    "counts": np.zeros((0, 8), int), "gains": np.zeros((0, 8), int), "damaged": np.zeros(0, bool)}
        return {k: np.concatenate([r[i] for r in rows]) for i, k in
                enumerate(("index", "time", "counter", "uv", "counts", "gains", "damaged"))}

    def line_settings(self) -> LineSettings:
        """The client's current line settings, read from the pty."""
        return LineSettings.from_termios(termios.tcgetattr(self._slave))

    def close(self) -> None:
        """The port vanishes: both ends of the pty close (a client's next read fails)."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._wake.set()
        with self._lock:
            for fd in (self._master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=2.0)
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- commands ----------------------------------------------------------------------------------
    def _serve_commands(self) -> None:
        while not self._closed.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if ready:
                with self._lock:
                    self._take_commands(block=0.0)

    def _take_commands(self, block: float) -> None:
        if self._closed.is_set():
            return
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:  # no client has the slave open
                return
            raise
        data = transmit(data, self.line_settings(), BOARD_LINE)
        if not self.board_on:
            if data:
                self._reply(COMMS_DOWN)  # the dongle, for the board it cannot reach
            return
        for byte in data:
            self._command(bytes([byte]))

    def _command(self, ch: bytes) -> None:
        now = self._t if self.lockstep else time.monotonic()
        if self._cmd and now > self._cmd_deadline:
            # checkMultiCharCmdTimer: a multi-character command not finished within 1 s is dropped
            # (MULTI_CHAR_COMMAND_TIMEOUT_MS); the firmware says so, and the character is a new command.
            self._cmd = bytearray()
            self._reply(MULTI_CHAR_TIMEOUT)
        if self._cmd or ch == b"x":
            if not self._cmd:
                self._cmd_deadline = now + MULTI_CHAR_TIMEOUT_S
            self._channel_char(ch)
            return
        if ch == b"v":
            self.streaming = False
            self.gains[:] = 24
            self.srb2[:] = True
            if self.reset_delay:
                time.sleep(self.reset_delay)
            self._reply(BANNER)
        elif ch == b"d":
            self.gains[:] = 24
            self.srb2[:] = True
            if self.streaming:
                self._restart_stream()  # streamSafeSetAllChannelsToDefault: stop, write, start
            else:
                self._reply(b"updating channel settings to default$$$")
        elif ch == b"b":
            self.streaming = True
            self._restart_stream()
            self._wake.set()
        elif ch == b"s":
            self.streaming = False

    def _channel_char(self, ch: bytes) -> None:
        """x CHANNEL POWER GAIN INPUT BIAS SRB2 SRB1 X, one character at a time, as the firmware parses it
        (OpenBCI_32bit_Library.cpp processIncomingChannelSettings): an early X or a 9th character that is
        not X aborts with a failure; values out of range are not refused but mapped (a gain to 24, a channel
        to 1: getGainForAsciiChar, getChannelCommandForAsciiChar). Replies only when not streaming."""
        self._cmd += ch
        n = len(self._cmd) - 1  # characters after the x
        if n == 0:
            return
        if ch == b"X" and n < 8:
            self._cmd = bytearray()
            if not self.streaming:
                self._reply(b"Failure: too few chars$$$")
            return
        if n < 8:
            return
        cmd, self._cmd = self._cmd.decode("latin-1"), bytearray()
        if ch != b"X":
            if not self.streaming:
                self._reply(b"Failure: Err: 9th char not X$$$")
            return
        channels = "12345678QWERTYUI"  # 9-16 (QWERTYUI) are the Daisy's: none here, nothing to set
        channel = max(channels.find(cmd[1]), 0)
        if channel < 8:
            self.gains[channel] = GAIN_CODES[int(cmd[3]) if cmd[3] in "0123456" else 6]
            self.srb2[channel] = cmd[6] == "1"  # getNumberForAsciiChar; only 1 (YES) closes SRB2
        if self.streaming:
            self._restart_stream()  # streamSafeChannelSettingsForChannel: stop, write, start
        else:
            self._reply(f"Success: Channel set for {channel + 1}$$$".encode())

    def _restart_stream(self) -> None:
        """streamStop() then streamStart(): startADS() sets the sample counter back to 0."""
        self.counter = 0
        self.sent = 0
        self.stream_bytes = 0
        self.t_start = self._t if self.lockstep else time.monotonic()

    def _reply(self, text: bytes) -> None:
        self._write(text)

    # -- stream ------------------------------------------------------------------------------------
    def _stream_real_time(self) -> None:
        while not self._closed.is_set():
            with self._lock:
                streaming, t0, sent = self.streaming, self.t_start, self.sent
                if streaming:
                    due = math.floor((time.monotonic() - t0) / self.period)
                    if due > sent:
                        self._emit(due - sent)
                        sent = due
            if not streaming:
                self._wake.wait(0.05)
                self._wake.clear()
                continue
            pause = t0 + (sent + 1) * self.period - time.monotonic()
            if pause > 0:
                self._closed.wait(pause)

    def _emit(self, n: int) -> int:
        if n <= 0:
            return 0
        k = self.sent + np.arange(n)
        t = self.t_start + (k + 1) * self.period
        t_participant = t if self.lockstep else t - self._origin
        uv = self.model.generate(self.activation.activation(t_participant))
        counts = quantize(uv, self.gains)
        counters = (self.counter + np.arange(n)) % 256
        damaged = np.zeros(n, bool)
        chunks = []
        for j, packet in enumerate(encode_packets(counters.tolist(), counts)):
            if self.faults.stall:
                damaged[j] = True
                continue
            wire, hurt = self._wire_faults(packet)
            damaged[j] = hurt
            chunks.append(wire)
        self.counter = int((self.counter + n) % 256)
        self.sent += n
        if self.record:
            self._hist.append((k, t, counters, uv, counts, np.tile(self.gains, (n, 1)), damaged))
        if chunks:
            self.stream_bytes += self._write(b"".join(chunks))
        return n

    def _wire_faults(self, packet: bytes) -> tuple[bytes, bool]:
        f, rng = self.faults, self._wire_rng
        if f.packet_loss and rng.random() < f.packet_loss:
            return b"", True
        if not (f.drop or f.corrupt or f.extra):
            return packet, False
        b = np.frombuffer(packet, np.uint8).copy()
        flip = rng.random(b.size) < f.corrupt
        b[flip] ^= rng.integers(1, 256, int(flip.sum()), dtype=np.uint8)
        keep = rng.random(b.size) >= f.drop
        out = b[keep].tobytes()
        hurt = bool(flip.any() or not keep.all())
        if rng.random() < f.extra:
            out += rng.integers(0, 256, int(rng.integers(1, 12)), dtype=np.uint8).tobytes()
        return out, hurt

    # -- the line ------------------------------------------------------------------------------------
    def _write(self, data: bytes) -> int:
        """Send ``data`` as the line carries it; the number of bytes that reached the pty."""
        if self._closed.is_set():
            return 0
        data = transmit(data, BOARD_LINE, self.line_settings())
        if not self.lockstep:  # the line carries 10 bits per byte at 115200 baud
            now = time.monotonic()
            wait = self._line_free - now
            if wait > 0:
                time.sleep(wait)
            self._line_free = max(now, self._line_free) + len(data) * 10 / BOARD_LINE.baud
        view = memoryview(data)
        while view and not self._closed.is_set():
            try:
                n = os.write(self._master, view)
                view = view[n:]
            except BlockingIOError:
                if not self.lockstep:
                    break  # nobody reads: a real board's bytes are lost in the dongle too
                select.select([], [self._master], [], 0.05)
            except OSError:
                break
        return len(data) - len(view)

    def _guard(self, fn):
        def run():
            try:
                fn()
            except BaseException as exc:  # a thread's failure is reported, not swallowed
                if not self._closed.is_set():
                    self.error = exc
        return run

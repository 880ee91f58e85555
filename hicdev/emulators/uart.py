"""What a UART receiver makes of bytes sent with other line settings.

A pseudo-terminal moves bytes whatever its termios say; a real serial link
does not. This module replays the physics: the sender's bytes become a bit
stream at its baud rate (start bit 0, data bits LSB first, optional parity,
stop bits 1, the line idle high between chunks), and a receiver with its own
settings finds each falling edge, samples every bit in its middle at its own
rate, and delivers a byte per frame. A frame whose stop bit reads 0 (or whose
parity is wrong) is an error: dropped with IGNPAR, marked ``\\xff\\x00`` before
the byte with PARMRK, read as ``\\x00`` otherwise (termios(3)). With equal
settings the bytes pass unchanged.
"""

from __future__ import annotations

import termios
from dataclasses import dataclass

import numpy as np

_SPEEDS = {getattr(termios, f"B{b}"): b for b in (
    50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800, 9600, 19200, 38400, 57600, 115200,
    230400, 460800, 500000, 576000, 921600, 1000000, 1152000, 1500000, 2000000, 2500000, 3000000,
    3500000, 4000000) if hasattr(termios, f"B{b}")}
_CSIZE = {termios.CS5: 5, termios.CS6: 6, termios.CS7: 7, termios.CS8: 8}


@dataclass(frozen=True)
class LineSettings:
    baud: int = 115200
    bits: int = 8
    parity: str = "N"   # N, E, O
    stop: int = 1
    ignpar: bool = False
    parmrk: bool = False

    @property
    def framing(self) -> tuple:
        return self.baud, self.bits, self.parity, self.stop

    def describe(self) -> str:
        return f"{self.baud} {self.bits}-{self.parity}-{self.stop}"

    @classmethod
    def from_termios(cls, attrs: list) -> "LineSettings":
        iflag, _, cflag, _, ispeed, _ = attrs[:6]
        parity = "N" if not cflag & termios.PARENB else ("O" if cflag & termios.PARODD else "E")
        return cls(baud=_SPEEDS.get(ispeed, 0), bits=_CSIZE[cflag & termios.CSIZE], parity=parity,
                   stop=2 if cflag & termios.CSTOPB else 1, ignpar=bool(iflag & termios.IGNPAR),
                   parmrk=bool(iflag & termios.PARMRK))


def _bits(data: bytes, line: LineSettings) -> np.ndarray:
    """The line level, one entry per bit time of the sender."""
    frames = []
    for byte in data:
        d = [(byte >> k) & 1 for k in range(line.bits)]
        p = [] if line.parity == "N" else [(sum(d) + (line.parity == "O")) % 2]
        frames.append([0] + d + p + [1] * line.stop)
    return np.array([b for f in frames for b in f] + [1], dtype=np.uint8)


def transmit(data: bytes, tx: LineSettings, rx: LineSettings) -> bytes:
    """The bytes a receiver with settings ``rx`` reads from ``data`` sent with ``tx``."""
    if tx.framing == rx.framing or not data:
        return bytes(data)
    if rx.baud <= 0:
        return b""  # B0: the line is hung up
    level = _bits(data, tx)
    t_tx, t_rx = 1.0 / tx.baud, 1.0 / rx.baud
    duration = len(level) * t_tx

    def at(t: float) -> int:
        k = int(t / t_tx)
        return int(level[k]) if k < len(level) else 1

    edges = np.flatnonzero((level[1:] == 0) & (level[:-1] == 1)) + 1
    edges = np.r_[0, edges] if level[0] == 0 else edges
    out = bytearray()
    free_at = 0.0  # the receiver hunts for a start bit from here on
    for e in edges:
        start = e * t_tx
        if start < free_at:
            continue
        if at(start + 0.5 * t_rx) != 0:
            free_at = start + 0.5 * t_rx
            continue  # a glitch, not a start bit
        bits = [at(start + (1.5 + k) * t_rx) for k in range(rx.bits)]
        n = 1 + rx.bits
        bad = False
        if rx.parity != "N":
            bad = at(start + (n + 0.5) * t_rx) != (sum(bits) + (rx.parity == "O")) % 2
            n += 1
        stops = [at(start + (n + 0.5 + k) * t_rx) for k in range(rx.stop)]
        bad = bad or not all(stops)
        free_at = start + (n + rx.stop - 0.5) * t_rx
        if free_at > duration + t_rx:
            break
        value = sum(b << k for k, b in enumerate(bits))
        if not bad:
            out.append(value)
        elif rx.parmrk:
            out += bytes([0xFF, 0x00, value])
        elif not rx.ignpar:
            out.append(0)
    return bytes(out)

"""Open a serial port from a URL-like string, the serial twin of :func:`hicdev.wire.bus.open_bus`.

Forms accepted (in rig files and on the command line):

- ``serial:/dev/ttyUSB0`` (an FTDI dongle such as the Cyton's), ``serial:/dev/pts/3``
  (a pseudo-terminal, e.g. ``hicdev emulate cyton``), ``serial:/tmp/cyton`` (a symlink
  to either);
- ``serial:COM3`` on Windows;
- any URL pyserial's ``serial_for_url`` knows, after the ``serial:`` prefix
  (``serial:rfc2217://host:4000``, ``serial:socket://host:7777``).

Line settings are explicit arguments, never part of the name: the device
decides them (the Cyton: 115200 8-N-1), not the rig file.
"""

from __future__ import annotations

from dataclasses import dataclass

import serial

SCHEME = "serial"


class SerialPortError(ValueError):
    """A port string that cannot be parsed or opened, with the reason."""


@dataclass(frozen=True)
class PortSpec:
    path: str

    @property
    def url(self) -> str:
        return f"{SCHEME}:{self.path}"


def parse_port(url: str) -> PortSpec:
    if not isinstance(url, str) or not url.startswith(SCHEME + ":"):
        raise SerialPortError(f"port {url!r}: expected serial:PATH, e.g. serial:/dev/ttyUSB0 or serial:/dev/pts/3")
    path = url[len(SCHEME) + 1:].strip()
    if not path:
        raise SerialPortError(f"port {url!r}: no device path after 'serial:'")
    return PortSpec(path)


def open_serial(spec: PortSpec | str, baudrate: int, timeout: float = 0.05, **line) -> serial.Serial:
    """Open the port raw (no echo, no line editing) with these line settings.

    ``line`` passes pyserial's ``bytesize``, ``parity``, ``stopbits`` (default 8-N-1).
    """
    if isinstance(spec, str):
        spec = parse_port(spec)
    try:
        return serial.serial_for_url(spec.path, baudrate=baudrate, timeout=timeout, write_timeout=1.0, **line)
    except (OSError, ValueError, serial.SerialException) as exc:
        raise SerialPortError(f"port {spec.url!r} cannot be opened: {exc}") from exc

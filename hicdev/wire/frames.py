"""Building ``can.Message`` objects on the hot path.

``can.Message(...)`` validates its arguments on every call (about 0.8 us
here). The frames our own code builds are standard 11-bit data frames of at
most 8 bytes whose IDs and lengths are checked where they are defined, so
:func:`data_frame` fills the same slots without the checks (about 0.3 us).
The result is an ordinary ``can.Message`` whose ``data`` is ``bytes`` rather than
a ``bytearray``: a frame on the wire does not change, and the recorder's taps and the
emulated nodes' ``bytes(msg.data)`` then copy nothing.
"""

from __future__ import annotations

import can

_new = object.__new__
_Message = can.Message


def data_frame(arb_id: int, data: bytes | bytearray = b"") -> can.Message:
    """A standard data frame; ``arb_id`` must be 0..0x7FF and ``data`` at most 8 bytes."""
    m = _new(_Message)
    m.timestamp = 0.0
    m.arbitration_id = arb_id
    m.is_extended_id = False
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = None
    m.dlc = len(data)
    m.data = data if type(data) is bytes else bytes(data)  # immutable: taps and nodes need no copy
    m.is_fd = False
    m.is_rx = True
    m.bitrate_switch = False
    m.error_state_indicator = False
    return m

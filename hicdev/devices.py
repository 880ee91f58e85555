"""Device interfaces: what controllers and experiments see of the hardware.

Nothing here is CAN-specific. A driver implements one of these over its wire;
controllers, the safety supervisor and the experiment engine use only these.
Units are SI (m, m/s, N, N·m, s).

The cyclic contract, as in ros2_control's hardware components: after each
SYNC the loop calls ``read()`` on every device (decode what arrived this
cycle), the controllers compute, then ``write()`` sends the staged commands.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np


class DeviceError(RuntimeError):
    """A device refused, timed out or reported a fault; the message says which and why."""


@dataclass
class DeviceEvent:
    """Something a device reports upward (fault, EMCY, heartbeat loss, saturation...)."""

    device: str
    kind: str  # "emcy", "fault", "heartbeat_lost", "saturation", "ack_missing", "frame_gap", "state"
    message: str
    time: float
    data: dict = field(default_factory=dict)
    critical: bool = True  # a critical event makes the safety supervisor stop the rig
    # How a critical event stops the rig: False (the default), every drive brakes on its quick-stop
    # ramp and then disables, as limits and the E-stop do; True, disable voltage at once, for when a
    # drive cannot be trusted to brake (its own fault) or cannot be reached (gone).
    disable_now: bool = False


EventSink = Callable[[DeviceEvent], None]


@runtime_checkable
class Axis(Protocol):
    """One position-controlled axis (cyclic synchronous position)."""

    name: str

    def enable(self) -> None: ...          # to operation enabled, every transition verified
    def disable(self) -> None: ...         # to switch on disabled
    def quick_stop(self) -> None: ...      # quick stop now (also sent from the safety path)
    def fault_reset(self) -> None: ...
    def emergency_stop(self, disable_now: bool = False) -> None: ...  # quick stop (+ disable), never blocks
    def set_target(self, position: float) -> None: ...  # staged, sent by write()
    def read(self) -> None: ...
    def write(self) -> None: ...
    @property
    def position(self) -> float: ...       # m, last sampled
    @property
    def velocity(self) -> float: ...       # m/s
    @property
    def state(self) -> str: ...            # CiA 402 state name
    @property
    def enabled(self) -> bool: ...
    @property
    def fresh(self) -> bool: ...           # the last read() took a new sample
    @property
    def pending(self) -> bool: ...         # a new sample arrived that read() has not taken yet


@runtime_checkable
class ForceSensor(Protocol):
    """A force/torque sensor."""

    name: str

    def start(self) -> None: ...           # configure and start synchronous output
    def zero(self) -> None: ...            # zero offsets
    def read(self) -> None: ...
    @property
    def wrench(self) -> np.ndarray: ...    # [Fx, Fy, Fz, Mx, My, Mz] in N and N·m
    @property
    def saturated(self) -> bool: ...
    @property
    def fresh(self) -> bool: ...           # the last read() took a new, consistent sample
    @property
    def pending(self) -> bool: ...         # a new sample arrived that read() has not taken yet


@dataclass
class EmgBlock:
    """Samples an EMG source delivered since the last read, oldest first.

    ``index`` counts samples since the stream started, including the ones the
    source knows it lost (a gap in ``index`` is a reported gap), so
    ``index / rate`` is the source's own clock. ``host_time`` is the host's
    monotonic clock when each sample's last byte arrived (for clock fits).
    """

    index: np.ndarray       # (n,) int64
    uv: np.ndarray          # (n, channels) float64, microvolts at the electrodes
    host_time: np.ndarray   # (n,) float64, s (time.monotonic)

    def __len__(self) -> int:
        return int(self.index.shape[0])


@runtime_checkable
class EmgSource(Protocol):
    """A multichannel surface-EMG amplifier streaming at a fixed rate."""

    name: str

    def start(self) -> None: ...           # start streaming (sample index 0 is the first sample after this)
    def stop(self) -> None: ...
    def read(self, min_samples: int = 0, timeout: float = 1.0) -> EmgBlock: ...  # new samples; waits for min_samples
    def close(self) -> None: ...
    @property
    def rate(self) -> float: ...           # Hz, nominal
    @property
    def channels(self) -> tuple[str, ...]: ...  # channel labels, e.g. ("FCR", "ECRL", "ch3", ...)
    @property
    def alive(self) -> bool: ...           # False once the link ended (closed, vanished, stalled)


@runtime_checkable
class WristEncoder(Protocol):
    """An angle sensor on a rotary handle (the wrist rig's encoders)."""

    name: str

    def zero(self) -> None: ...            # the angle reads 0 here from now on
    def read(self) -> None: ...
    @property
    def angle(self) -> float: ...          # rad, last sampled
    @property
    def velocity(self) -> float: ...       # rad/s, from consecutive samples
    @property
    def fresh(self) -> bool: ...           # the last read() took a new sample
    @property
    def pending(self) -> bool: ...         # a new sample arrived that read() has not taken yet
    @property
    def healthy(self) -> bool: ...         # no alarm and the sensor is heard


@runtime_checkable
class WristActuator(Protocol):
    """A torque-controlled motor on a rotary handle with a torque sensor (the wrist rig's actuators)."""

    name: str

    def enable(self) -> None: ...
    def disable(self) -> None: ...
    def emergency_stop(self) -> None: ...  # torque zero and the motor off now, never blocks
    def set_torque(self, torque: float) -> None: ...  # N m, staged, sent by write()
    def read(self) -> None: ...
    def write(self) -> None: ...
    @property
    def commanded_torque(self) -> float: ...  # N m, as sent (after the converter's resolution)
    @property
    def measured_torque(self) -> float: ...   # N m, the torque sensor's last sample
    @property
    def enabled(self) -> bool: ...
    @property
    def fault(self) -> bool: ...              # the amplifier reports a fault
    @property
    def fresh(self) -> bool: ...
    @property
    def pending(self) -> bool: ...

"""Emulated JR3 force/torque sensor behind the UC3M mbed CAN board.

The node answers the firmware's commands (shared definitions in
:mod:`hicdev.specs.jr3`) and publishes what the sensor would measure of
``applied_wrench``, which the rig sets before each ``advance()``:

    wrench -> first-order low-pass (the firmware's, every 128.5 us)
           -> counts = wrench * 16384 / FS (moments: * 16384 * 10 / FS)
           -> + measurement noise -> - offsets -> round, clip at +-16384

Modelling choices (not firmware facts):

- the board's filter runs from power-on and starts at the wrench applied then
  (the real board has been acquiring for seconds before anyone talks to it);
- zero offsets stores the current noise-free filtered reading as the offset,
  subtracted after the filter;
- noise is white, Gaussian, added to each published sample after the filter;
- a board whose sensor is not connected (``sensor_connected=False``) stays
  "not initialised": it sends no boot-up, acknowledges with state 1 and
  never streams;
- asynchronous mode publishes on ``tick(now)`` every period and not on SYNC.

Default full scales (N, and 0.1 N m for moments) fit a JR3-67M25-class
sensor; they are a project choice, the real ones are read with the
full-scale queries.
"""

from __future__ import annotations

from typing import Sequence

import can
import numpy as np

from hicdev.emulators.node import SyncedNode
from hicdev.specs import jr3 as spec
from hicdev.specs.jr3 import NEW, Jr3Command, Jr3IdMap, Jr3State

DEFAULT_FULL_SCALES = (200, 200, 400, 120, 120, 120)  # Fx, Fy, Fz [N]; Mx, My, Mz [0.1 N m]

_STOPPED, _SYNC, _ASYNC = 0, 1, 2
_MODE_NAMES = ("stopped", "sync", "async")
_FS = spec.FULL_SCALE_COUNTS
_TICK = spec.FILTER_TICK_S
_DECAY_CACHE_MAX = 64
_pack_sample = spec.SAMPLE.pack


def _check_full_scales(full_scales: Sequence[int]) -> tuple[int, ...]:
    values = tuple(full_scales)
    if len(values) != 6 or any(not isinstance(v, int) or not 1 <= v <= 0xFFFF for v in values):
        raise ValueError(f"JR3 full scales {full_scales!r}: need 6 integers 1..65535 "
                         "(Fx, Fy, Fz in N; Mx, My, Mz in 0.1 N m)")
    return values


class Jr3BoardNode(SyncedNode):
    """One JR3 board on the bus; starts powered off: call :meth:`power_on`."""

    def __init__(
        self,
        node_id: int = 1,
        full_scales: Sequence[int] = DEFAULT_FULL_SCALES,
        id_map: Jr3IdMap = NEW,
        noise_std: float = 0.0,
        moment_noise_std: float = 0.0,
        seed: int = 0,
        sensor_connected: bool = True,
    ):
        self.node_id = spec.check_node(node_id)
        self.id_map = id_map
        self.full_scales = _check_full_scales(full_scales)
        if noise_std < 0 or moment_noise_std < 0:
            raise ValueError(f"JR3 noise std must be >= 0 (got forces {noise_std} N, moments {moment_noise_std} N m)")
        self.sensor_connected = sensor_connected
        self.applied_wrench: list[float] = [0.0] * 6  # N, N m; set by the rig before advance()
        self._np_rng = np.random.default_rng(seed)
        self._noise_blk: list[float] = []
        self._noise_i = 0
        fs = self.full_scales
        self._counts_per_unit = tuple([_FS / fs[i] for i in range(3)] + [_FS * 10 / fs[i] for i in range(3, 6)])
        self._noise_std = (float(noise_std),) * 3 + (float(moment_noise_std),) * 3  # N, N m
        self._noisy = any(self._noise_std)
        self._ack_id = id_map.ack + node_id
        self._forces_id = id_map.forces + node_id
        self._moments_id = id_map.moments + node_id
        self._boot_id = id_map.boot_up + node_id
        self._commands = {name: getattr(self, "_cmd_" + name) for name in id_map.command_bases().values()}
        # Test hooks (not firmware behaviour): drop published frames, stop acknowledging.
        self.acks_muted = False
        self._drop_forces = 0
        self._drop_moments = 0
        self.commands_handled = 0
        self.last_command: Jr3Command | None = None
        self.powered = False
        self._clear()

    # -- power -------------------------------------------------------------
    def _clear(self) -> None:
        self._state = Jr3State.NOT_INITIALISED
        self._ready = False
        self._mode = _STOPPED
        self._set_cutoff(0.0)
        self._filtered = [float(v) for v in self.applied_wrench]
        self._offsets = [0.0] * 6
        self._carry = 0.0
        self._counter = 0
        self._async_period = 0.0
        self._next_due: float | None = None

    def power_on(self) -> None:
        """Boot: initialise from the sensor and, if that worked, send the boot-up frame."""
        self.powered = True
        self._clear()
        self._initialise()
        if self._state == Jr3State.READY:
            self.send(self._boot_id, b"")

    def power_off(self) -> None:
        self.powered = False
        self._mode = _STOPPED

    def _initialise(self) -> None:
        self._state = Jr3State.READY if self.sensor_connected else Jr3State.NOT_INITIALISED
        self._ready = self._state == Jr3State.READY

    # -- test hooks --------------------------------------------------------
    def drop_samples(self, count: int, frames: str = "both") -> None:
        """TEST HOOK: do not send the next ``count`` samples' frames ("both", "forces" or "moments").

        The frame counter still advances, as if the frames were lost on the
        bus, so a receiver sees a gap (or mismatched counters).
        """
        if frames not in ("both", "forces", "moments"):
            raise ValueError(f"drop_samples frames={frames!r}: use 'both', 'forces' or 'moments'")
        if frames in ("both", "forces"):
            self._drop_forces += count
        if frames in ("both", "moments"):
            self._drop_moments += count

    # -- commands ----------------------------------------------------------
    def accepts(self, arb_id: int) -> bool:
        return arb_id & spec.NODE_MASK == self.node_id  # the firmware's own filter

    def handle(self, msg: can.Message) -> None:
        arb_id = msg.arbitration_id
        if not self.powered or arb_id & spec.NODE_MASK != self.node_id:
            return
        cmd = spec.decode_command(arb_id, bytes(msg.data), self.id_map)
        if cmd is None:
            return  # the firmware ignores unsupported functions
        self.commands_handled += 1
        self.last_command = cmd
        self._commands[cmd.name](cmd)

    def _ack(self, full_scales: tuple[int, int, int] | None = None) -> None:
        if not self.acks_muted:
            self.send(self._ack_id, spec.encode_ack(self._state, full_scales))

    def _cmd_start_sync(self, cmd: Jr3Command) -> None:
        self._set_cutoff(cmd.cutoff_hz)
        if self._state == Jr3State.READY:
            self._mode = _SYNC
        self._ack()

    def _cmd_start_async(self, cmd: Jr3Command) -> None:
        self._set_cutoff(cmd.cutoff_hz)
        self._async_period = cmd.period_us * 1e-6  # 0: a sample on every tick
        self._next_due = None
        if self._state == Jr3State.READY:
            self._mode = _ASYNC
        self._ack()

    def _cmd_stop(self, cmd: Jr3Command) -> None:
        self._mode = _STOPPED
        self._ack()

    def _cmd_zero_offsets(self, cmd: Jr3Command) -> None:
        k = self._counts_per_unit
        self._offsets = [self._filtered[i] * k[i] for i in range(6)]
        self._ack()

    def _cmd_set_filter(self, cmd: Jr3Command) -> None:
        self._set_cutoff(cmd.cutoff_hz)
        self._ack()

    def _cmd_get_state(self, cmd: Jr3Command) -> None:
        self._ack()

    def _cmd_get_fs_forces(self, cmd: Jr3Command) -> None:
        fs = self.full_scales
        if self.id_map.full_scales_in_ack:
            self._ack(fs[:3])
            return
        # One query for both (older firmware): the full scales in data frames, then the ack.
        self.send(self._forces_id, spec.FULL_SCALE_SAMPLE.pack(fs[0], fs[1], fs[2], 0))
        self.send(self._moments_id, spec.FULL_SCALE_SAMPLE.pack(fs[3], fs[4], fs[5], 0))
        self._ack()

    def _cmd_get_fs_moments(self, cmd: Jr3Command) -> None:
        self._ack(self.full_scales[3:])

    def _cmd_reset(self, cmd: Jr3Command) -> None:
        self._initialise()
        self._ack()

    def _set_cutoff(self, cutoff_hz: float) -> None:
        self._cutoff_hz = cutoff_hz
        self._alpha = spec.filter_alpha(cutoff_hz)
        self._decay: dict[int, float] = {}

    # -- physics and publishing (hot path) ---------------------------------
    def advance(self, dt: float) -> None:
        """Run the firmware filter for the whole ticks in ``dt`` (the fraction carries over)."""
        if not self.powered:
            return
        total = self._carry + dt
        n = int(total / _TICK)
        self._carry = total - n * _TICK
        if n <= 0:
            return
        x = self.applied_wrench
        y = self._filtered
        if self._alpha >= 1.0:
            y[:] = x
            return
        d = self._decay.get(n)
        if d is None:  # closed form of n steps of y += alpha * (x - y)
            if len(self._decay) >= _DECAY_CACHE_MAX:
                self._decay.clear()
            d = self._decay[n] = (1.0 - self._alpha) ** n
        for i in range(6):
            xi = x[i]
            y[i] = xi + (y[i] - xi) * d

    def sync_publish(self) -> None:
        if self._mode == _SYNC:
            self._publish()

    def tick(self, now: float) -> None:
        if self._mode != _ASYNC:
            return
        due = self._next_due
        if due is None or now >= due - 1e-9:
            self._publish()
            self._next_due = now + self._async_period  # the firmware waits a period after each send

    def _draw_noise(self) -> list[float]:
        """Standard normal draws for 1024 samples at once (one numpy call, not 6 per sample)."""
        return self._np_rng.standard_normal(6 * 1024).tolist()

    def _counts(self) -> tuple[int, ...]:
        """The six counts of the current sample (unrolled: this runs once per sample)."""
        y0, y1, y2, y3, y4, y5 = self._filtered
        k0, k1, k2, k3, k4, k5 = self._counts_per_unit
        o0, o1, o2, o3, o4, o5 = self._offsets
        if self._noisy:
            i = self._noise_i
            blk = self._noise_blk
            if i + 6 > len(blk):
                blk = self._noise_blk = self._draw_noise()
                i = 0
            s0, s1, s2, s3, s4, s5 = self._noise_std
            y0 += s0 * blk[i]
            y1 += s1 * blk[i + 1]
            y2 += s2 * blk[i + 2]
            y3 += s3 * blk[i + 3]
            y4 += s4 * blk[i + 4]
            y5 += s5 * blk[i + 5]
            self._noise_i = i + 6
        c = (round(y0 * k0 - o0), round(y1 * k1 - o1), round(y2 * k2 - o2),
             round(y3 * k3 - o3), round(y4 * k4 - o4), round(y5 * k5 - o5))
        if -_FS <= min(c) and max(c) <= _FS:
            return c
        return tuple(_FS if r > _FS else -_FS if r < -_FS else r for r in c)  # saturated

    def _publish(self) -> None:
        if not self._ready:
            return
        c0, c1, c2, c3, c4, c5 = self._counts()
        counter = self._counter
        self._counter = (counter + 1) & 0xFFFF
        if self._drop_forces:
            self._drop_forces -= 1
        else:
            self.send(self._forces_id, _pack_sample(c0, c1, c2, counter))
        if self._drop_moments:
            self._drop_moments -= 1
        else:
            self.send(self._moments_id, _pack_sample(c3, c4, c5, counter))

    # -- observation (tests, rig) ------------------------------------------
    @property
    def state(self) -> Jr3State:
        return self._state

    @property
    def mode(self) -> str:
        return _MODE_NAMES[self._mode]

    @property
    def cutoff_hz(self) -> float:
        return self._cutoff_hz

    @property
    def async_period(self) -> float:
        return self._async_period

    @property
    def counter(self) -> int:
        """Frame counter of the next sample."""
        return self._counter

    @property
    def filtered(self) -> tuple[float, ...]:
        """The filter's state in N and N m (before offsets)."""
        return tuple(self._filtered)

    @property
    def offsets(self) -> tuple[float, ...]:
        """Offsets in counts."""
        return tuple(self._offsets)

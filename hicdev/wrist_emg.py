"""Surface EMG on the dual wrist rig: one Cyton board, FCR and ECRL of both participants, on control time.

:class:`WristEmg` is a device of :class:`~hicdev.wrist_rig.WristDyadRig` (its
``read()`` runs once per control cycle, after the CAN devices): every
:data:`STEP_S` of control time it takes the samples the board sent, maps them
onto control time and records them raw on :data:`RAW_TOPIC`; when the rig
closes it records the processed envelope (:func:`hicdev.analysis.emg.envelope`,
100 Hz) on :data:`ENVELOPE_TOPIC`.

The clock (docs/emg.md, "The clock"): in lockstep the emulator in this process
is advanced to the control time of every :data:`EXCHANGE_STEPS`-th step and
the step waits until the driver has parsed every byte it wrote, so sample k is
at ``t_start + (k + 1) / 250``
exactly; in real time the host's monotonic arrival times are fitted by
:func:`~hicdev.analysis.emg.fit_sample_clock` (the board's start and its
crystal's drift), refitted every :data:`REFIT_S` (each fit an ``emg.clock``
event), and a sample's monotonic time goes onto control time with the
offset of the cycle that records it (control time lags the wall by the
deadlines a starved loop skipped).

With ``emg.port = "pty"`` the Cyton emulator serves a pseudo-terminal here,
fed by the emulated participants' torque-calibrated activations (ground truth
``a_fcr``, ``a_ecrl`` in N m) as ``|a| / mvc_torque``. A fault of the link is a
device event: critical ones (stalled, garbled, port closed) stop the session
safely through the rig's supervisor; resyncs and gaps are recorded.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import json
import threading
import time
from functools import lru_cache

import numpy as np

from hicdev.config import EmgConfig, WristDyadConfig
from hicdev.devices import DeviceError, DeviceEvent

RAW_TOPIC = "/emg/raw"
ENVELOPE_TOPIC = "/emg/envelope"
CLOCK_EVENT = "emg.clock"
MUSCLES = ("fcr1", "ecrl1", "fcr2", "ecrl2")  # participant 1 then 2 (handles h1, h2)
STEP_S = 0.01        # control time between two reads of the board
# Lockstep with the emulator here: the participants' activations are sampled every step, but the emulator
# is advanced and the board read only every this many steps. The samples are the same (each is generated
# from the activations around its own time); a pty exchange costs about as much as the samples it carries.
EXCHANGE_STEPS = 4
HISTORY_STEPS = max(64, 4 * EXCHANGE_STEPS)  # activation samples kept for the emulator: several exchanges' worth
REFIT_S = 10.0       # real time: the clock is refitted this often ...
FIT_SAMPLES = 5000   # ... on the latest this many arrivals (20 s; a fit costs milliseconds of the loop)
FIRST_FIT_S = 1.0    # real time: samples are held until this much stream has arrived, then fitted
WAIT_S = 10.0        # lockstep: wall seconds a step waits for the reader (only a hung reader reaches it)
_GAIN_SEED, _GAIN_SECONDS = 20261216, 240.0  # the noise-free run behind the true gains


def board_channels(emg: EmgConfig) -> list[int]:
    """0-based board channels of :data:`MUSCLES`."""
    return [emg.fcr[0] - 1, emg.ecrl[0] - 1, emg.fcr[1] - 1, emg.ecrl[1] - 1]


def emg_model_config(emg: EmgConfig):
    from hicdev.models.emg import EmgModelConfig

    e = emg.emulator
    return EmgModelConfig(fs=250.0, muscle_channels=tuple(board_channels(emg)),
                          mvc_rms_uv=(e.mvc_rms_uv[0], e.mvc_rms_uv[1]) * 2, channel_gain=tuple(e.channel_gain),
                          electrode_noise_uv=e.electrode_noise_uv, mains_uv=e.mains_uv)


@lru_cache(maxsize=None)
def unit_envelope() -> float:
    """The mean processed envelope (uV) of the model's EMG at 1 uV RMS, noise-free (no electrode or
    amplifier noise, no mains), through :func:`~hicdev.analysis.emg.envelope`: a long seeded run."""
    from hicdev.analysis.emg import envelope
    from hicdev.models.emg import EmgModelConfig, SurfaceEmgModel

    model = SurfaceEmgModel(EmgModelConfig(fs=250.0, channels=1, muscle_channels=(0,), mvc_rms_uv=(1.0,),
                                           channel_gain=(1.0,), electrode_noise_uv=0.0, amplifier_noise_uv=0.0,
                                           mains_uv=0.0), seed=_GAIN_SEED)
    n = int(_GAIN_SECONDS * 250)
    uv = model.generate(np.ones((n, 1)))[:, 0]
    _, env = envelope(uv, (np.arange(n) + 1) / 250.0, 250.0)
    return float(np.mean(env[200:-200]))  # 2 s off each end: no filter edges


def true_gains(emg: EmgConfig) -> dict[str, float]:
    """The emulated participants' true torque per unit of processed envelope (N m / uV), per muscle."""
    e, unit = emg.emulator, unit_envelope()
    out = {}
    for key, ch in zip(MUSCLES, board_channels(emg)):
        m = 0 if key.startswith("fcr") else 1
        out[key] = e.mvc_torque[m] / (e.mvc_rms_uv[m] * e.channel_gain[ch] * unit)
    return out


class ParticipantActivations:
    """The emulator's activation source: the participants' FCR/ECRL, sampled each step, interpolated.

    Times are the emulator's (:meth:`CytonEmulator.now`); before the first sample and after the last the
    nearest sample holds.
    """

    def __init__(self, participants, mvc_torque: tuple[float, float]):
        self.participants = participants
        self.mvc = np.array([mvc_torque[0], mvc_torque[1]] * 2, dtype=float)
        self._t: list[float] = []
        self._rows: list[np.ndarray] = []
        self._lock = threading.Lock()

    def sample(self, t: float) -> None:
        row = np.zeros(4)
        for i, p in enumerate(self.participants or []):
            gt = p.ground_truth() if hasattr(p, "ground_truth") else {}
            row[2 * i] = abs(float(gt.get("a_fcr", 0.0)))
            row[2 * i + 1] = abs(float(gt.get("a_ecrl", 0.0)))
        with self._lock:
            if self._t and t <= self._t[-1]:
                self._t[-1], self._rows[-1] = t, row / self.mvc
            else:
                self._t.append(t)
                self._rows.append(row / self.mvc)

    def activation(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        with self._lock:
            if not self._t or not t.size:
                return np.zeros((t.shape[0], 4))
            # Recent history is enough (samples are asked for as they are due): the last HISTORY_STEPS steps
            # at most, and of those only the ones around t, which give np.interp the same neighbours as all.
            k = max(0, len(self._t) - HISTORY_STEPS)
            lo = max(k, bisect.bisect_right(self._t, float(t.min())) - 1)
            hi = max(lo + 1, bisect.bisect_left(self._t, float(t.max())) + 1)
            ts, rows = np.array(self._t[lo:hi]), np.array(self._rows[lo:hi])
            if len(self._t) > 4096:
                del self._t[:-HISTORY_STEPS], self._rows[:-HISTORY_STEPS]
        return np.column_stack([np.interp(t, ts, rows[:, c]) for c in range(4)])


class WristEmg:
    """The EMG board of a wrist rig file's ``[emg]``, as a device of the control loop."""

    pending = True  # never waited for after SYNC: not a CAN device
    fresh = True

    def __init__(self, config: WristDyadConfig, *, lockstep: bool, participants, now, on_event,
                 seed: int = 0):
        from hicdev.drivers.cyton import CytonBoard

        self.config, self.cfg = config, config.emg
        self.lockstep = lockstep
        self.name = "emg"
        self._now = now              # control time (the rig port's clock)
        self._on_event = on_event
        self.t = 0.0                 # control time of the step being taken
        self.emulator = None
        self.activations = None
        self.recorder = None
        self._raw_ch = self._env_ch = None
        self._next_step = None
        self._steps = 0              # lockstep: steps taken, for EXCHANGE_STEPS
        self._pending_events: collections.deque = collections.deque()  # from the board's reader thread
        self._idx: list[np.ndarray] = []
        self._uv: list[np.ndarray] = []
        self._arrival: list[np.ndarray] = []   # real time: host monotonic arrival times
        self._times: list[np.ndarray] = []     # control times of the samples recorded
        self._held: list[tuple[np.ndarray, np.ndarray]] = []  # real time: rows before the first clock fit
        self.clock = None
        self._next_fit = None
        self.started = False
        self.finished = False
        port = self.cfg.port
        if port == "pty":
            from hicdev.emulators.cyton import CytonEmulator

            self.activations = ParticipantActivations(participants, self.cfg.emulator.mvc_torque)
            drift = 0.0 if lockstep else self.cfg.emulator.drift_ppm  # lockstep: the board's clock is simulated
            self.emulator = CytonEmulator(self.activations, seed=seed, lockstep=lockstep,
                                          model=emg_model_config(self.cfg), drift_ppm=drift)
            port = "serial:" + self.emulator.path
        clock = (lambda: self.t) if lockstep else time.monotonic
        labels = ["-"] * 8
        for key, ch in zip(MUSCLES, board_channels(self.cfg)):
            labels[ch] = key
        self.board = CytonBoard(port, "emg", channels=tuple(labels), gains=tuple(self.cfg.gains),
                                on_event=self._event, stall_timeout=self.cfg.stall_timeout_s,
                                baudrate=self.cfg.baud, clock=clock, supervise_in_reader=not lockstep,
                                reader_thread=not (lockstep and self.emulator is not None),
                                bipolar=tuple(board_channels(self.cfg)) if self.cfg.wiring == "bipolar" else ())

    # -- life cycle ------------------------------------------------------------------------------
    def attach(self, recorder) -> None:
        """Record on ``recorder``: the channels, and the board's configuration as metadata ``emg``."""
        if recorder is None:
            return
        self.recorder = recorder
        fields = {"index": "", **{f"ch{i + 1}": "uV" for i in range(8)}}
        self._raw_ch = recorder.define_channel(
            RAW_TOPIC, fields, "Cyton samples in uV at the electrodes per board channel, at their control time "
            "(index: samples since the stream started, lost ones counted)")
        self._env_ch = recorder.define_channel(
            ENVELOPE_TOPIC, {k: "uV" for k in MUSCLES},
            "processed EMG envelope at 100 Hz (high-pass 20 Hz, mains notches, rectified, 40 Hz low-pass, "
            "100 Hz, Savitzky-Golay 5th order 10 Hz; docs/emg.md), written when the session closes")
        md = {"port": self.cfg.port, "baud": str(self.cfg.baud), "rate_hz": "250",
              "channels": json.dumps(dict(zip(MUSCLES, [c + 1 for c in board_channels(self.cfg)]))),
              "gains": json.dumps(list(self.cfg.gains)), "emulated": str(self.emulator is not None).lower()}
        if self.emulator is not None:
            md["true_gain_nm_per_uv"] = json.dumps(true_gains(self.cfg))
            md["mvc_torque_nm"] = json.dumps(list(self.cfg.emulator.mvc_torque))
        recorder.add_metadata("emg", md)

    def start(self) -> None:
        """Soft reset, channel settings, start streaming (bring-up, before the amplifiers are enabled)."""
        self.t = self._now()
        self.board.open()
        self.board.start()
        if self.emulator is not None and self.lockstep:
            deadline = time.monotonic() + WAIT_S
            while not self.emulator.streaming and time.monotonic() < deadline:
                self.emulator.advance(self.t)  # takes the 'b' at this control time
                time.sleep(0.001)
            if not self.emulator.streaming:
                raise DeviceError("emg: the Cyton emulator did not start streaming")
        self.started = True
        self._next_step = self.t + STEP_S

    def read(self) -> None:
        """Once per control cycle; the work is done every :data:`STEP_S`."""
        if not self.started or self.finished:
            return
        t = self._now()
        if t + 1e-9 < self._next_step:
            return
        self._next_step += STEP_S * max(1, int((t - self._next_step) / STEP_S + 1e-9) + 1)
        self.step(t)

    def step(self, t: float, exchange: bool = False) -> None:
        """Sample the activations (emulated), take the board's samples and events; ``exchange`` forces the
        lockstep emulator's exchange on a step that would not make it (the session's last)."""
        self.t = t
        board = self.board
        if self.lockstep:
            if self.emulator is not None:
                self.activations.sample(t)
                self._steps += 1
                if self._steps % EXCHANGE_STEPS and not exchange:
                    return
                self.emulator.advance(t)
                if board.alive:
                    board.wait_stream_bytes(self.emulator.stream_bytes, WAIT_S)
            board.supervise(t)
        elif self.emulator is not None:
            self.activations.sample(self.emulator.now())
        block = board.read(0, timeout=0.0)
        if block.index.size:
            self._take(block, t)
        self._deliver_events()

    def _take(self, block, t: float) -> None:
        if self.lockstep:
            self._write(block.index, block.uv, self._lockstep_times(block.index))
            return
        self._arrival.append(block.host_time)
        self._held.append((block.index, block.uv))
        if self.clock is None and sum(len(a) for a in self._arrival) < FIRST_FIT_S * 250:
            return
        if self.clock is None or t >= self._next_fit:
            self._fit(t)
        self._write_held()

    def _write_held(self) -> None:
        offset = time.monotonic() - self._now()  # monotonic -> control time, this cycle
        for index, uv in self._held:
            self._write(index, uv, self.clock.times(index) - offset)
        self._held = []

    def _lockstep_times(self, index: np.ndarray) -> np.ndarray:
        from hicdev.analysis.emg import lockstep_clock

        if self.clock is None:
            start = self.emulator.t_start if self.emulator is not None else 0.0
            self.clock = lockstep_clock(start, 250.0)
        return self.clock.times(index)

    def _fit(self, t: float) -> None:
        from hicdev.analysis.emg import fit_sample_clock

        index = np.concatenate([*self._idx, *(i for i, _ in self._held)])
        arrival = np.concatenate(self._arrival)
        self.clock = fit_sample_clock(index[-FIT_SAMPLES:], arrival[-FIT_SAMPLES:], 250.0)
        self._next_fit = t + REFIT_S
        offset = time.monotonic() - self._now()
        self._record_event(t, CLOCK_EVENT, {"start": self.clock.start - offset, "period": self.clock.period,
                                            "drift_ppm": self.clock.drift_ppm, "samples": int(index.size)})

    def _write(self, index: np.ndarray, uv: np.ndarray, times: np.ndarray) -> None:
        self._idx.append(index)
        self._uv.append(uv)
        self._times.append(times)
        if self._raw_ch is None:
            return
        for k, ts, row in zip(index.tolist(), times.tolist(), uv.tolist()):
            self._raw_ch.write(ts, (k, *row))

    def _event(self, ev: DeviceEvent) -> None:
        """A board event, from whichever thread: kept for the control thread's next step."""
        self._pending_events.append(ev)

    def _deliver_events(self) -> None:
        """The board's events to the rig (supervisor, recording), on the control thread, on control time."""
        while self._pending_events:
            ev = self._pending_events.popleft()
            self._on_event(dataclasses.replace(ev, time=self.t))

    def _record_event(self, t: float, kind: str, fields: dict) -> None:
        if self.recorder is not None:
            self.recorder.event(t, kind, **fields)

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(index, uv (n, 8), control time) of every sample recorded so far."""
        if not self._idx:
            return np.zeros(0, np.int64), np.zeros((0, 8)), np.zeros(0)
        return np.concatenate(self._idx), np.concatenate(self._uv), np.concatenate(self._times)

    def finish(self) -> None:
        """Stop the stream; the samples not yet recorded and the envelope go to the recording. Idempotent."""
        if self.finished:
            return
        self.finished = True
        if self.started:
            if self.board.alive:
                try:
                    self.step(self._now(), exchange=True)  # the samples up to the session's last cycle
                except Exception:
                    pass
            try:
                self.board.stop()
            except Exception:
                pass
            block = self.board.read(0, timeout=0.0)
            if block.index.size:
                self._take(block, self.t)
            self._deliver_events()
        if self._held and sum(len(i) for i, _ in self._held) >= 2:  # real time, too short for the first fit
            self._fit(self.t)
            self._write_held()
        index, uv, times = self.samples()
        if self._env_ch is None or index.size == 0:
            return
        from hicdev.analysis.emg import envelope

        try:
            t_env, env = envelope(uv[:, board_channels(self.cfg)], times, 250.0)
        except ValueError as exc:  # too short a stream for the filters
            self._record_event(self.t, "emg.envelope_skipped", {"reason": str(exc)})
            return
        for ts, row in zip(t_env.tolist(), env.tolist()):
            self._env_ch.write(ts, tuple(row))

    def close(self) -> None:
        """Finish (see :meth:`finish`), let go of the port, and close the emulator. Idempotent."""
        try:
            self.finish()
        finally:
            self.board.close()
            if self.emulator is not None:
                self.emulator.close()

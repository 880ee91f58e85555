"""Surface EMG at the electrodes, from muscle activations: pure numpy/scipy, seeded, no wire.

What a bipolar surface electrode pair over a muscle delivers to an amplifier
(the figures are assumed, typical of forearm surface EMG; docs/emg.md):

- the muscle's interference signal: Gaussian noise band-limited to 20-100 Hz
  (at the Cyton's 250 Hz the band must stay below Nyquist) whose RMS is
  ``activation * mvc_rms_uv * channel_gain`` -- the amplitude of surface EMG grows
  with activation (De Luca 1997) and the channel gain stands for electrode
  placement and skin impedance;
- electrode noise (white, ``electrode_noise_uv`` RMS) and the amplifier's
  input-referred noise (white, ``amplifier_noise_uv`` RMS; the ADS1299 datasheet
  gives about 1 uV peak-to-peak in 70 Hz at gain 24);
- 50 Hz mains pickup with a fixed phase per channel;
- faults: a loose electrode (contact mostly lost: EMG x 0.05, mains x 50, a slow
  baseline wander of ``loose_wander_uv``) and saturation (an electrode's DC
  polarisation of ``saturation_offset_uv``, beyond the ADC's range).

Channels without a muscle carry the noise and mains only. Generation is
sequential and chunk-invariant: the same samples come out whether asked for
in one block or many (random draws and filter states run on).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
from scipy import signal

MUSCLES = ("FCR", "ECRL")
_BLOCK = 250  # noise is drawn this many samples at a time


class ActivationSource(Protocol):
    """The emulated participant's muscle activations, as the EMG sees them.

    The wrist model implements this later; for now :class:`ConstantActivation`
    and :class:`ActivationFunction` stand in.
    """

    def activation(self, t: np.ndarray) -> np.ndarray:
        """(n, 2) activations of FCR and ECRL in [0, 1] at times t (s)."""


@dataclass(frozen=True)
class ConstantActivation:
    fcr: float = 0.0
    ecrl: float = 0.0

    def activation(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.broadcast_to(np.array([self.fcr, self.ecrl]), (t.shape[0], 2)).copy()


class ActivationFunction:
    """Activations as a function of time: ``fn(t) -> (fcr, ecrl)``, each an array like t."""

    def __init__(self, fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]):
        self.fn = fn

    def activation(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        fcr, ecrl = self.fn(t)
        return np.column_stack([np.broadcast_to(fcr, t.shape), np.broadcast_to(ecrl, t.shape)]).astype(float)


@dataclass(frozen=True)
class EmgModelConfig:
    fs: float = 250.0
    channels: int = 8
    muscle_channels: tuple[int, int] = (0, 1)   # board channel (0-based) of FCR, ECRL
    mvc_rms_uv: tuple[float, float] = (250.0, 200.0)  # assumed RMS at full activation
    channel_gain: tuple[float, ...] = (1.0,) * 8
    band_hz: tuple[float, float] = (20.0, 100.0)
    electrode_noise_uv: float = 2.0
    amplifier_noise_uv: float = 0.2
    mains_hz: float = 50.0
    mains_uv: float = 10.0
    loose_wander_uv: float = 500.0
    saturation_offset_uv: float = 300_000.0   # 0.3 V: beyond 4.5 V / 24 = 187.5 mV


class SurfaceEmgModel:
    """Raw electrode voltages (uV) for consecutive samples at ``config.fs``."""

    def __init__(self, config: EmgModelConfig = EmgModelConfig(), seed: int = 0):
        c = config
        if len(c.channel_gain) != c.channels:
            raise ValueError(f"channel_gain needs {c.channels} values, got {len(c.channel_gain)}")
        if not 0 < c.band_hz[0] < c.band_hz[1] < c.fs / 2:
            raise ValueError(f"EMG band {c.band_hz} Hz must lie inside (0, fs/2 = {c.fs / 2})")
        self.config = c
        self._rng = np.random.default_rng(seed)
        self._sos = signal.butter(4, c.band_hz, btype="bandpass", fs=c.fs, output="sos")
        impulse = signal.sosfilt(self._sos, np.r_[1.0, np.zeros(int(20 * c.fs) - 1)])
        self._unit = 1.0 / np.sqrt(np.sum(impulse**2))  # white noise through the band: unit variance
        self._zi = np.zeros((self._sos.shape[0], 2, c.channels))
        self._mains_phase = self._rng.uniform(0, 2 * np.pi, c.channels)
        self._mains_w = 2 * np.pi * c.mains_hz
        self._mains_amp = c.mains_uv * np.ones(c.channels)
        self._channel_gain = np.asarray(c.channel_gain, dtype=float)
        unique = len(set(c.muscle_channels)) == len(c.muscle_channels)
        self._muscle_ch = np.array(c.muscle_channels, dtype=np.intp) if unique else None
        self._mvc = np.asarray(c.mvc_rms_uv[:len(c.muscle_channels)], dtype=float)
        self._wander = np.zeros(c.channels)
        self._wander_alpha = np.exp(-2 * np.pi * 1.0 / c.fs)  # 1 Hz first-order wander
        self._pool = np.zeros((4, 0, c.channels))
        self.loose: set[int] = set()
        self.saturated: set[int] = set()
        self.sample = 0

    def set_fault(self, kind: str, channel: int, on: bool = True) -> None:
        if not 0 <= channel < self.config.channels:
            raise ValueError(f"channel {channel} not in 0..{self.config.channels - 1}")
        faults = {"loose": self.loose, "saturation": self.saturated}.get(kind)
        if faults is None:
            raise ValueError(f"unknown electrode fault {kind!r} (loose, saturation)")
        (faults.add if on else faults.discard)(channel)

    def generate(self, activation: np.ndarray) -> np.ndarray:
        """(n, channels) uV for the next n samples, given (n, 2) FCR/ECRL activations."""
        c = self.config
        a = np.clip(np.asarray(activation, dtype=float), 0.0, 1.0)
        n = a.shape[0]
        band, electrode, amplifier, wander = self._noise(n)
        amplitude = np.zeros((n, c.channels))
        if self._muscle_ch is not None:
            amplitude[:, self._muscle_ch] = a[:, :self._muscle_ch.size] * self._mvc
        else:  # two muscles on one channel: the last one's, as the config lists them
            for m, ch in enumerate(c.muscle_channels):
                amplitude[:, ch] = a[:, m] * c.mvc_rms_uv[m]
        emg = band * amplitude * self._channel_gain
        t = (self.sample + np.arange(n)) / c.fs
        mains_amp = self._mains_amp
        if self.loose:
            mains_gain = np.ones(c.channels)
            for ch in self.loose:
                emg[:, ch] *= 0.05
                mains_gain[ch] = 50.0
            mains_amp = c.mains_uv * mains_gain
        mains = mains_amp * np.sin(self._mains_w * t[:, None] + self._mains_phase)
        uv = emg + c.electrode_noise_uv * electrode + c.amplifier_noise_uv * amplifier + mains
        for ch in self.loose:
            uv[:, ch] += wander[:, ch]
        for ch in self.saturated:
            uv[:, ch] += c.saturation_offset_uv
        self.sample += n
        return uv

    def _noise(self, n: int) -> np.ndarray:
        """The next n rows of the activation-free sources (unit band noise, electrode, amplifier, wander),
        drawn and filtered in fixed blocks so any way of asking gives the same samples."""
        blocks, have = [self._pool], self._pool.shape[1]
        while have < n:
            draws = self._rng.standard_normal((_BLOCK, 4, self.config.channels))
            band, self._zi = signal.sosfilt(self._sos, draws[:, 0], axis=0, zi=self._zi)
            blocks.append(np.stack([band * self._unit, draws[:, 1], draws[:, 2], self._wander_run(draws[:, 3])]))
            have += _BLOCK
        pool = np.concatenate(blocks, axis=1) if len(blocks) > 1 else self._pool
        out, self._pool = pool[:, :n], pool[:, n:]
        return out

    def _wander_run(self, white: np.ndarray) -> np.ndarray:
        """First-order low-pass of white noise, scaled to ``loose_wander_uv`` RMS, state carried on."""
        alpha = self._wander_alpha
        scale = self.config.loose_wander_uv * np.sqrt(1 - alpha**2)
        out, zf = signal.lfilter([scale], [1.0, -alpha], white, axis=0, zi=(alpha * self._wander)[None, :])
        self._wander = zf[0] / alpha
        return out

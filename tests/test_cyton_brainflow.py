"""BrainFlow (an independent Cyton client) reads the emulated board on its pseudo-terminal."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hicdev.emulators.cyton import CytonEmulator
from hicdev.models.emg import ActivationFunction

brainflow = pytest.importorskip("brainflow", reason="brainflow is in the [test] extra: pip install -e '.[test]'")
from brainflow.board_shim import BoardIds, BoardShim, BrainFlowInputParams  # noqa: E402


def arrival_rate(stamps: np.ndarray) -> float:
    """Samples per second from arrival times, robust to a loaded machine.

    Load only ever delays an arrival, never advances it, so the sample that
    arrived with the least delay in the first and in the last quarter of the
    stream (least ``stamp - k / 250``) lie on the board's own clock, up to the
    smallest latency each quarter saw (ms against the 1.5 s between them). A
    least-squares fit is pulled by a burst that arrives late at either end.
    """
    n = stamps.size
    k = np.arange(n)
    lag = stamps - k / 250.0
    q = n // 4
    i = int(np.argmin(lag[:q]))
    j = n - q + int(np.argmin(lag[n - q:]))
    return (j - i) / (stamps[j] - stamps[i])


def test_arrival_rate_ignores_late_bursts_and_sees_a_wrong_rate():
    k = np.arange(1000)
    stamps = 100.0 + k / 250.0 + 0.001
    stamps[200:260] += np.linspace(0.3, 0.0, 60)   # a stall, then a burst caught up
    stamps[-50:] += 0.2                            # the last samples late
    assert arrival_rate(stamps) == pytest.approx(250.0, rel=1e-6)
    assert arrival_rate(100.0 + k / 240.0) == pytest.approx(240.0, rel=1e-6)


def test_brainflow_reads_the_emulator_at_250_hz_in_sequence_with_the_generated_microvolts():
    activation = ActivationFunction(lambda t: (0.3 + 0.2 * np.sin(2 * t), 0.1 + 0.0 * t))
    with CytonEmulator(activation, seed=3, record=True) as emu:
        params = BrainFlowInputParams()
        params.serial_port = emu.path
        BoardShim.disable_board_logger()
        board = BoardShim(BoardIds.CYTON_BOARD, params)
        board.prepare_session()
        try:
            board.start_stream()
            time.sleep(3.0)
            data = board.get_board_data()
            board.stop_stream()
        finally:
            board.release_session()
            del board  # its finaliser must not run at interpreter shutdown
        history = emu.history()
    bid = BoardIds.CYTON_BOARD.value
    package = data[BoardShim.get_package_num_channel(bid)]
    stamps = data[BoardShim.get_timestamp_channel(bid)]
    eeg = data[BoardShim.get_eeg_channels(bid)].T
    n = package.size
    assert n >= 500
    assert arrival_rate(stamps) == pytest.approx(250.0, rel=0.02)  # BrainFlow's own arrival time stamps
    assert package.tolist() == (np.arange(n) % 256).tolist()  # package numbers in sequence, none lost
    assert np.array_equal(package, history["counter"][:n])
    scale = 4.5 / (2**23 - 1) / 24 * 1e6
    assert np.allclose(eeg, history["counts"][:n] * scale, rtol=1e-12, atol=1e-9)
    assert np.max(np.abs(eeg - history["uv"][:n])) <= scale / 2 + 1e-9
    assert np.std(eeg[:, 0]) > 5 * np.std(eeg[:, 4])           # FCR carries EMG, channel 5 noise and mains

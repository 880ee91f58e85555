"""`hicdev emulate cyton` in its own process; the driver opens it by the port name of its symlink."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.drivers.cyton import CytonBoard

HICDEV = str(Path(sys.executable).with_name("hicdev"))


def test_emulate_cyton_serves_a_pty_at_a_stable_link(tmp_path):
    link = tmp_path / "cyton"
    proc = subprocess.Popen([HICDEV, "emulate", "cyton", "--link", str(link), "--seed", "4",
                             "--activation", "0.5,0", "--fault", "saturation:8", "--duration", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline().split()
        assert first[1] == str(link) and os.path.realpath(link) == first[0]
        # Timeouts only a dead emulator reaches (a loaded machine can take seconds to answer): no bounds.
        board = CytonBoard(f"serial:{link}", reply_timeout=30.0)
        try:
            assert board.open().startswith("OpenBCI V3")
            board.start()
            block = board.read(min_samples=100, timeout=30.0)
        finally:
            board.close()
        assert len(block) >= 100 and block.index[0] == 0
        assert np.std(block.uv[:, 0]) > 5 * np.std(block.uv[:, 2])     # FCR active, channel 3 noise
        assert np.allclose(block.uv[:, 7], 4.5e6 / 24, rtol=1e-6)       # channel 8 saturated
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "served" in err and not link.exists()


def test_emulate_cyton_refuses_options_of_the_can_rig_and_bad_values():
    runner = CliRunner()
    out = runner.invoke(main, ["emulate", "cyton", "--lockstep"])
    assert out.exit_code == 1 and "wall clock" in out.output
    out = runner.invoke(main, ["emulate", "cyton", "--activation", "2,0"])
    assert out.exit_code == 1 and "[0, 1]" in out.output
    out = runner.invoke(main, ["emulate", "cyton", "--fault", "loose:9"])
    assert out.exit_code == 1 and "channel 1-8" in out.output
    out = runner.invoke(main, ["emulate", "cyton", "--seed", "-1"])
    assert out.exit_code == 1 and ">= 0" in out.output

"""`hicdev run admittance --lockstep` of 60 s with recording: one seed, one recording, byte for byte."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from hicdev.cli import main


def run(out, seed: int) -> bytes:
    res = CliRunner().invoke(main, ["run", "admittance", "--lockstep", "--duration", "60", "--seed", str(seed),
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "ran 60000 cycles" in res.output
    return out.read_bytes()


@pytest.mark.slow
def test_a_60_s_cli_run_records_the_same_bytes_for_the_same_seed(tmp_path):
    # The background recorder hands the child 1200 batches: every flush boundary of a long run counts.
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = run(tmp_path / "a" / "run.mcap", 5)
    assert run(tmp_path / "b" / "run.mcap", 5) == first

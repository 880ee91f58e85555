"""`hicdev export parquet|mat`: every channel with its units, events and frames, read back with pandas and scipy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import scipy.io
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.config import load_rig
from hicdev.recording import read_recording
from hicdev.session import run_admittance

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "run.mcap"
    run_admittance(load_rig(ROOT / "rigs" / "linear-axes.toml"), 0.3, lockstep=True, seed=3, out=path)
    return path


def test_export_parquet_writes_every_channel_with_units(recording, tmp_path):
    res = CliRunner().invoke(main, ["export", "parquet", str(recording), "-o", str(tmp_path / "pq")])
    assert res.exit_code == 0, res.output
    rec = read_recording(recording)
    for topic, cols in rec.channels.items():
        name = topic.strip("/").replace("/", "_")
        df = pd.read_parquet(tmp_path / "pq" / f"{name}.parquet")
        assert list(df.columns) == ["t", *rec.units[topic]]
        np.testing.assert_array_equal(df["t"].to_numpy(), cols["t"])
        for field, unit in rec.units[topic].items():
            if unit:
                np.testing.assert_array_equal(df[field].to_numpy(), cols[field])
        schema = pq.read_schema(tmp_path / "pq" / f"{name}.parquet")
        assert {f: schema.field(f).metadata[b"unit"].decode() for f in rec.units[topic]} == rec.units[topic]
        assert schema.field("t").metadata[b"unit"] == b"s"
        assert json.loads(schema.metadata[b"units"])["t"] == "s"
    force = pd.read_parquet(tmp_path / "pq" / "force.parquet")
    assert len(force) == 300 and force["fx"].abs().max() > 0  # 0.3 s at 1 kHz, a hand pushing
    events = pd.read_parquet(tmp_path / "pq" / "events.parquet")
    assert list(events["kind"]) == [e["kind"] for e in rec.events]
    assert "rig.enabled" in set(events["kind"])
    enabled = events[events["kind"] == "rig.enabled"].iloc[0]
    assert json.loads(enabled["fields"]) == {"axes": "x1,x2"}
    frames = pd.read_parquet(tmp_path / "pq" / "can_frames.parquet")
    assert len(frames) == len(rec.frames) and frames["data"].iloc[-1] == rec.frames.payload(len(rec.frames) - 1)


def test_export_mat_holds_channels_units_events(recording, tmp_path):
    res = CliRunner().invoke(main, ["export", "mat", str(recording), "-o", str(tmp_path / "mat")])
    assert res.exit_code == 0, res.output
    rec = read_recording(recording)
    m = scipy.io.loadmat(tmp_path / "mat" / "run.mat", simplify_cells=True)
    np.testing.assert_array_equal(m["axes"]["x1"], rec.channels["/axes"]["x1"])
    np.testing.assert_array_equal(m["force"]["t"], rec.channels["/force"]["t"])
    assert m["units"]["force"]["fx"] == "N" and m["units"]["axes"]["v1"] == "m/s" and m["units"]["axes"]["t"] == "s"
    assert m["topics"]["admittance"] == "/admittance"
    assert list(m["events"]["kind"]) == [e["kind"] for e in rec.events]
    assert len(m["events"]["t"]) == len(rec.events)
    assert len(m["can_frames"]["t"]) == len(rec.frames)
    assert m["metadata"]["run"]["seed"] == "3"


def test_export_of_a_file_that_is_not_a_recording_is_one_line(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    res = CliRunner().invoke(main, ["export", "parquet", str(bad), "-o", str(tmp_path / "out")])
    assert res.exit_code != 0 and "Traceback" not in res.output and res.output.startswith("Error:")

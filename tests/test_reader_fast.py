"""The fast channel reader (read_channels) reads what the per-record walk reads, also from bad files."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from mcap.writer import Writer

from hicdev.analysis import recordings
from hicdev.recording import Recorder, reader
from hicdev.recording.reader import read_channels, read_channels_walk

AXES = {"x1": "m", "x2": "m", "v1": "m/s", "statusword1": ""}
FORCE = {"fx": "N", "fy": "N", "mz": "N m"}
TOPICS = ("/axes", "/force", "/mode", "/empty")


def write_session(path, n: int = 400) -> None:
    """1 kHz cycles, a chunk per 20 ms: numbers of every form, a text channel, a skipped one, frames, events."""
    rec = Recorder(path, metadata={"protocol": {"task": "static"}}, flush_interval=0.02)
    axes = rec.define_channel("/axes", AXES, "positions")
    force = rec.define_channel("/force", FORCE)
    mode = rec.define_channel("/mode", {"state": "", "count": ""})
    other = rec.define_channel("/skipped", {"a": "m"})
    rec.define_channel("/empty", {"b": "m"})
    for k in range(n):
        t = k * 1e-3
        rec.frame(t, 0x181, bytes([k % 256, 1, 2]), True)
        rec.frame(t, 0x201, b"\x2c\x7d" * (k % 4), False)  # ',' and '}' bytes in a frame
        x = math.sin(k / 7) * 10.0 ** (k % 9 - 6)  # 1e-6 ... 1e2, exponents and long fractions
        axes.write(t, [x, -x if k % 5 else 0.0, math.nan if k == 17 else float(k % 3), 0x1637 + k])
        force.write(t, [1e-20 * k if k % 11 == 0 else 0.5 * k, -3.0, 0 if k % 7 else 1e300])
        mode.write(t, ["ENABLED" if k < 300 else "FAULT", k // 50])
        other.write(t, [t])
        if k % 100 == 0:
            rec.event(t, "trial.start", trial=k // 100, gain=1.5, note=None)
        rec.tick(t)
    rec.close()


def assert_same(fast, ref) -> None:
    assert fast.truncated == ref.truncated
    assert fast.problems == ref.problems
    assert fast.metadata == ref.metadata and fast.events == ref.events and fast.units == ref.units
    assert list(fast.channels) == list(ref.channels)
    for topic, cols in ref.channels.items():
        assert list(fast.channels[topic]) == list(cols), topic
        for name, want in cols.items():
            got = fast.channels[topic][name]
            assert got.dtype == want.dtype and got.shape == want.shape, (topic, name, got.dtype, want.dtype)
            if want.dtype == object:
                assert list(got) == list(want), (topic, name)
            else:
                np.testing.assert_array_equal(got, want, err_msg=f"{topic} {name}")


@pytest.fixture
def small_batches(monkeypatch):
    """Batches of a few chunks, so a file has several and a bad chunk shares a batch with good ones."""
    monkeypatch.setattr(reader._Pass, "BATCH_BYTES", 3000)


@pytest.fixture
def no_full_walk(monkeypatch):
    """Counts the reads that fell back to the whole-file walk (an index found lying)."""
    calls = []

    def walk(path, topics):
        calls.append(path)
        return read_channels_walk(path, topics)

    monkeypatch.setattr(reader, "read_channels_walk", walk)
    return calls


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    path = tmp_path_factory.mktemp("fast") / "session.mcap"
    write_session(path)
    return path


@pytest.mark.parametrize("threaded", [True, False])
def test_same_arrays_events_and_metadata_as_the_walk(session, small_batches, monkeypatch, threaded):
    monkeypatch.setattr(reader._Pass, "THREADED", threaded)
    ref = read_channels_walk(session, TOPICS)
    assert not ref.truncated and ref.problems == [] and len(ref.channels["/axes"]["t"]) == 400
    assert ref.channels["/mode"]["state"].dtype == object  # the JSON path, as the walk decodes it
    walked = []
    monkeypatch.setattr(reader, "_walk_chunk", lambda *a: walked.append(a) or ("end", frozenset()))
    monkeypatch.setattr(reader, "_walk_file", None)  # the fast path walks no record of a whole file
    fast = read_channels(session, TOPICS)
    assert walked == []  # nor a chunk: the indexes tile every one
    assert_same(fast, ref)
    assert np.isnan(fast.channels["/axes"]["v1"][17]) and fast.channels["/axes"]["statusword1"].dtype == np.int64
    assert "/skipped" not in fast.channels and fast.frames.t.size == 0


def test_columns_not_chosen_are_read_when_first_used(session, small_batches):
    fast = read_channels(session, TOPICS, {"/axes": ("x1",), "/force": ()})
    cols = fast.channels["/axes"]
    assert list(cols) == ["t", "x1", "x2", "v1", "statusword1"]
    assert "x2" not in cols._cols  # not parsed yet
    assert_same(fast, read_channels_walk(session, TOPICS))  # reads them now
    with pytest.raises(KeyError):
        cols["nope"]


def test_a_file_cut_anywhere_reads_as_the_walk_reads_it(session, small_batches, no_full_walk, tmp_path):
    good = session.read_bytes()
    bad = tmp_path / "cut.mcap"
    cuts = [*range(len(good) - 1, len(good) - 4000, -97), len(good) // 2, len(good) // 3, 4000, 30, 8, 3, 0]
    for cut in cuts:
        bad.write_bytes(good[:cut])
        ref = read_channels_walk(bad, TOPICS)
        assert_same(read_channels(bad, TOPICS), ref)
    assert no_full_walk == []  # a killed writer's file is read the fast way: only its last chunk walked


def test_flipped_bytes_read_as_the_walk_reads_them(session, small_batches, tmp_path):
    good = session.read_bytes()
    bad = tmp_path / "flipped.mcap"
    for pos in range(40, len(good), max(1, len(good) // 150)):
        data = bytearray(good)
        data[pos] ^= 0x5A
        bad.write_bytes(bytes(data))
        try:
            ref = read_channels_walk(bad, TOPICS)
        except ValueError:  # e.g. the magic itself: both say so
            with pytest.raises(ValueError):
                read_channels(bad, TOPICS)
            continue
        assert_same(read_channels(bad, TOPICS), ref)


def _message_indexes(data: bytes) -> list[int]:
    """File offsets of the message index records (walking the top level)."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x07:
            out.append(pos)
        if op == 0x0F:
            break
        pos += 9 + length
    return out


def test_an_index_that_lies_is_not_believed(session, small_batches, no_full_walk, tmp_path):
    good = session.read_bytes()
    bad = tmp_path / "lies.mcap"
    for at in _message_indexes(good)[2:40:3]:
        data = bytearray(good)
        count = struct.unpack_from("<I", data, at + 11)[0] // 16
        pair = at + 15 + 16 * (count // 2)
        offset = struct.unpack_from("<Q", data, pair + 8)[0]
        struct.pack_into("<Q", data, pair + 8, offset + 31)  # one message later than it is
        bad.write_bytes(bytes(data))
        assert_same(read_channels(bad, TOPICS), read_channels_walk(bad, TOPICS))
    assert no_full_walk  # some lies were only found by the numpy check, and the file walked
    data = bytearray(good)
    for at in _message_indexes(good):  # no index at all: every chunk walked
        data[at] = 0x0D  # a metadata index record instead, which the reader skips
    bad.write_bytes(bytes(data))
    assert_same(read_channels(bad, TOPICS), read_channels_walk(bad, TOPICS))


def test_a_file_of_the_mcap_library_reads_as_the_walk_reads_it(tmp_path):
    """Its chunks hold schema and channel records too, and the channel is defined mid-file."""
    path = tmp_path / "lib.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=2000)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        md = {"hicdev.fields": '["x1", "x2"]', "hicdev.units": '{"x1": "m", "x2": ""}'}
        early = w.register_channel("/force", "json", sid, {"hicdev.fields": '["fx"]'})
        for k in range(300):
            w.add_message(early, k * 1_000_000, b'{"fx":%d}' % k, k * 1_000_000)
        axes = w.register_channel("/axes", "json", sid, md)
        for k in range(300):
            w.add_message(axes, (300 + k) * 1_000_000, b'{"x1":%.6g,"x2":%d}' % (k / 7, k), 0)
        w.finish()
    ref = read_channels_walk(path, TOPICS)
    assert len(ref.channels["/axes"]["t"]) == 300
    assert_same(read_channels(path, TOPICS), ref)


def test_the_analysis_reads_its_channels_through_it(tmp_path):
    path = tmp_path / "analysis.mcap"
    rec = Recorder(path, flush_interval=0.05)
    axes = rec.define_channel("/axes", {"x1": "m", "x2": "m", "statusword1": ""})
    force = rec.define_channel("/force", {f: "N" for f in ("fx", "fy", "fz", "mx", "my", "mz")})
    adm = rec.define_channel("/admittance", {"upert1": "N", "upert2": "N", "v1": "m/s"})
    for k in range(300):
        t = k * 1e-3
        axes.write(t, [0.1 * math.sin(k / 9), 0.2, 5687])
        force.write(t, [k * 0.25, -1.0, 0, 0, 0, 0])
        adm.write(t, [0 if k < 150 else 4.5, 0, 1e-5 * k])
        rec.event(t, "phase.wait", trial=1) if k == 10 else None
        rec.tick(t)
    rec.close()
    got = recordings.read_recording(path)
    ref = read_channels_walk(path, (*recordings.TOPICS, "/events"))
    assert_same(got, ref)
    assert [e["kind"] for e in got.events] == ["phase.wait"]


def test_a_channel_of_json_booleans_reads_as_the_walk_reads_it(tmp_path):
    """true/false are not numbers for numpy's parser: the channel takes the JSON path, not an exception."""
    path = tmp_path / "flags.mcap"
    rec = Recorder(path, flush_interval=0.02)
    amps = rec.define_channel("/amps", {"enable1": "", "fault1": "", "current1": "A"})
    for k in range(50):
        amps.write(k * 1e-3, [k > 10, False, 0.1 * k])
        rec.tick(k * 1e-3)
    rec.close()
    ref = read_channels_walk(path, ("/amps",))
    fast = read_channels(path, ("/amps",))
    assert_same(fast, ref)
    assert list(fast.channels["/amps"]["enable1"][9:13]) == [False, False, True, True]

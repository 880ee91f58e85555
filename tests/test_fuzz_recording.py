"""Fuzzing the MCAP reader and repair with truncated and corrupted recordings.

One small session (several chunks, numbers, text, frames, events) is written
once; each example damages a copy. Properties: read_recording raises nothing
for a file that starts as an MCAP file (the documented ValueError is for one
that does not); what it reads of each channel is a prefix of the intact
recording for a cut file, and every message of a chunk that lies wholly
before the first damaged byte is read; a chunk that is damaged inside its
data is skipped while the chunks after it are still read; read_channels
reads exactly what read_channels_walk reads; repair writes a file that the
mcap library reads in full, holding what read_recording read.
"""

from __future__ import annotations

import math
import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from mcap.reader import make_reader

from hicdev.recording import Recorder
from hicdev.recording.reader import read_channels, read_channels_walk, read_recording, repair
from hicdev.recording.writer import OP_CHUNK

TOPICS = ("/axes", "/mode")
_cache: dict[str, object] = {}


def _write(path) -> None:
    rec = Recorder(path, metadata={"protocol": {"task": "fuzz"}}, flush_interval=0.01)
    axes = rec.define_channel("/axes", {"x1": "m", "v1": "m/s"}, "positions")
    mode = rec.define_channel("/mode", {"state": "", "count": ""})
    for k in range(120):
        t = k * 1e-3
        rec.frame(t, 0x181, bytes([k % 256, 1, 2]), True)
        axes.write(t, [math.sin(k / 7), float(k)])
        mode.write(t, ["ENABLED" if k < 80 else "FAULT", k // 10])
        if k % 40 == 0:
            rec.event(t, "trial.start", trial=k // 40)
        rec.tick(t)
    rec.close()


def _original():
    """(bytes, chunk spans, the intact read) of the session, written once per test process."""
    if "original" in _cache:
        return _cache["original"]
    path = _dir() / "session.mcap"
    _write(path)
    data = path.read_bytes()
    chunks = []  # (start, end) byte spans of the top-level chunk records
    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == OP_CHUNK:
            chunks.append((pos, pos + 9 + length))
        pos += 9 + length
    assert len(chunks) >= 4, "the session should span several chunks"
    ref = read_recording(path)
    assert not ref.truncated and not ref.problems
    _cache["original"] = data, chunks, ref
    return _cache["original"]


def _dir() -> Path:
    if "dir" not in _cache:
        _cache["dir"] = Path(tempfile.mkdtemp(prefix="hicdev-fuzz-"))
    return _cache["dir"]


@pytest.fixture(scope="module", autouse=True)
def _cleanup():
    yield
    if "dir" in _cache:
        shutil.rmtree(_cache.pop("dir"), ignore_errors=True)
    _cache.clear()


def _rows(rec) -> dict[str, int]:
    return {t: len(next(iter(rec.channels[t].values()))) if t in rec.channels and rec.channels[t] else 0
            for t in TOPICS}


def _is_prefix(got, ref) -> None:
    for topic in TOPICS:
        cols = got.channels.get(topic, {})
        for name, want in ref.channels[topic].items():
            if name not in cols:
                continue
            have = cols[name]
            assert len(have) <= len(want)
            if want.dtype == object:
                assert list(have) == list(want[:len(have)]), (topic, name)
            else:
                np.testing.assert_array_equal(have, want[:len(have)], err_msg=f"{topic} {name}")


def _chunks_before(chunks, pos) -> int:
    return sum(1 for _, end in chunks if end <= pos)


def _rows_in_first(path_dir, data, chunks, k) -> dict[str, int]:
    """Rows per topic in the first k chunks (a file cut right after chunk k)."""
    key = f"rows{k}"
    if key not in _cache:
        p = path_dir / f"cut{k}.mcap"
        p.write_bytes(data[:chunks[k - 1][1]] if k else data[:8])
        _cache[key] = _rows(read_recording(p))
    return _cache[key]


@given(cut=st.integers(1, 100_000))
def test_a_cut_file_reads_a_prefix_with_every_chunk_before_the_cut(cut):
    data, chunks, ref = _original()
    cut = cut % len(data) or 1
    d = _dir()
    p = d / "cut.mcap"
    p.write_bytes(data[:cut])
    got = read_recording(p)
    assert got.problems or cut == len(data)  # a cut file says so
    _is_prefix(got, ref)
    floor = _rows_in_first(d, data, chunks, _chunks_before(chunks, cut))
    rows = _rows(got)
    assert all(rows[t] >= floor[t] for t in TOPICS), (cut, rows, floor)


damage = st.lists(st.tuples(st.integers(0, 100_000), st.integers(1, 255)), min_size=1, max_size=6)


def _damaged(data, hits) -> tuple[bytes, int]:
    buf = bytearray(data)
    first = len(buf)
    for pos, x in hits:
        pos = 8 + pos % (len(buf) - 8)  # keep the magic: a file that is no MCAP file raises, as documented
        buf[pos] ^= x
        first = min(first, pos)
    return bytes(buf), first


@given(hits=damage)
def test_a_corrupted_file_reads_every_chunk_before_the_damage(hits):
    data, chunks, ref = _original()
    bad, first = _damaged(data, hits)
    d = _dir()
    p = d / "bad.mcap"
    p.write_bytes(bad)
    got = read_recording(p)
    floor = _rows_in_first(d, data, chunks, _chunks_before(chunks, first))
    rows = _rows(got)
    assert all(rows[t] >= floor[t] for t in TOPICS), (hits, rows, floor)
    assert not any("\n" in problem for problem in got.problems)


@given(k=st.integers(0, 100), offset=st.integers(0, 10_000), x=st.integers(1, 255))
def test_a_chunk_damaged_inside_its_data_is_skipped_and_the_rest_is_read(k, offset, x):
    data, chunks, ref = _original()
    start, end = chunks[k % len(chunks)]
    head = 9 + 8 + 8 + 8 + 4 + 4 + 4 + 8  # record header, start, end, size, crc, "zstd" name, stored length
    if end - start <= head:
        return
    pos = start + head + offset % (end - start - head)
    buf = bytearray(data)
    buf[pos] ^= x
    p = _dir() / "one.mcap"
    p.write_bytes(bytes(buf))
    got = read_recording(p)
    rows, total = _rows(got), _rows(ref)
    if not got.problems:  # a flip that leaves the decompressed records as they were (CRC right): harmless
        assert rows == total
        return
    assert any("chunk" in m for m in got.problems), got.problems
    d = _dir()
    i = k % len(chunks)
    before, through = _rows_in_first(d, data, chunks, i), _rows_in_first(d, data, chunks, i + 1)
    for t in TOPICS:  # exactly that chunk's rows are lost
        assert rows[t] == total[t] - (through[t] - before[t]), (t, rows, total)


@settings(max_examples=max(10, settings.default.max_examples // 3))
@given(hits=damage, cut=st.integers(0, 100_000))
def test_fast_reader_and_repair_agree_with_the_walk_on_damaged_files(hits, cut):
    data, chunks, ref = _original()
    bad, _ = _damaged(data, hits)
    bad = bad[:max(9, cut % (len(bad) + 1))]
    d = _dir()
    p = d / "bad2.mcap"
    p.write_bytes(bad)
    walk = read_channels_walk(p, TOPICS)
    fast = read_channels(p, TOPICS)
    assert fast.truncated == walk.truncated and fast.problems == walk.problems and fast.events == walk.events
    for topic, cols in walk.channels.items():
        for name, want in cols.items():
            got = fast.channels[topic][name]
            if want.dtype == object:
                assert list(got) == list(want)
            else:
                np.testing.assert_array_equal(got, want)
    full = read_recording(p)
    out = d / "repaired.mcap"
    n = repair(p, out)
    with open(out, "rb") as f:
        count = sum(1 for _ in make_reader(f).iter_messages())
    assert count == n == sum(full.message_counts.values())


# Found by fuzzing: one flipped byte in a channel record (outside any chunk, so no CRC) made its
# fields or units metadata invalid JSON, and read_recording, read_channels and repair's callers
# raised JSONDecodeError instead of reading the file.
@pytest.mark.parametrize("good, bad", [(b'{"x1": "m", "v1": "m/s"}', b'{"x1": "m",!"v1": "m/s"}'),
                                       (b'["x1", "v1"]', b'["x1",!"v1"]')])
def test_found_by_fuzzing_damaged_channel_metadata_is_reported_and_the_messages_read(good, bad):
    data, chunks, ref = _original()
    assert good in data
    p = _dir() / "metadata.mcap"
    p.write_bytes(data.replace(good, bad, 1))  # the data section's channel record (the summary repeats it)
    got = read_recording(p)
    assert any("/axes: channel metadata damaged" in m for m in got.problems), got.problems
    assert len(got.channels["/axes"]["x1"]) == len(ref.channels["/axes"]["x1"])
    np.testing.assert_array_equal(got.channels["/axes"]["x1"], ref.channels["/axes"]["x1"])
    assert got.units["/axes"] == {"x1": "", "v1": ""}  # no units once they cannot be read
    fast = read_channels(p, ["/axes"])
    assert fast.problems == read_channels_walk(p, ["/axes"]).problems == got.problems

"""Fuzzing the Cyton packet parser and sequencer: streams with garbage, cut anywhere.

Properties: the parser never raises and gives the same packets however the
bytes are chunked; a clean stream yields every packet; garbage inserted
between packets is skipped and every intact packet after it is still yielded
(resynchronisation), so nothing valid is lost to one bad burst; the sequencer
gives strictly increasing sample indices whose gaps add up to the lost count.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, strategies as st

from hicdev.drivers.cyton import FOOTERS, HEADER, PACKET_LEN, PacketParser, _Sequencer, decode_counts

body = st.binary(min_size=30, max_size=30)  # 24 channel bytes + 6 aux bytes: any values, 0xA0 included
footer = st.sampled_from(list(FOOTERS))


def packet(counter: int, data: bytes, foot: int) -> bytes:
    return bytes((HEADER, counter & 0xFF)) + data + bytes((foot,))


@st.composite
def streams(draw, garbage=st.binary(min_size=1, max_size=80), max_packets=30):
    """(bytes, packets): consecutive counters from a random start; garbage between some packets."""
    n = draw(st.integers(1, max_packets))
    start = draw(st.integers(0, 255))
    frames = [packet(start + k, draw(body), draw(footer)) for k in range(n)]
    out = bytearray()
    dirty = []  # index of each packet that follows garbage
    for k, f in enumerate(frames):
        if k and draw(st.integers(0, 5)) == 0:
            out += draw(garbage)
            dirty.append(k)
        out += f
    return bytes(out), frames, dirty


def parse(data: bytes, cuts=()) -> list:
    p = PacketParser()
    got = []
    last = 0
    for c in sorted(set(cuts)):
        got += p.feed(data[last:c])
        last = c
    got += p.feed(data[last:])
    got += p.flush()
    return got


def frame_bytes(pk) -> tuple:
    return pk.counter, tuple(int(x) for x in pk.counts), pk.aux, pk.footer


def expected(frames) -> list:
    out = []
    for f in frames:
        out.append((f[1], tuple(int(x) for x in decode_counts(f[2:26])[0]), f[26:32], f[32]))
    return out


@given(data=st.binary(max_size=400), cuts=st.lists(st.integers(0, 400), max_size=10))
def test_parser_never_raises_and_chunking_does_not_matter(data, cuts):
    whole = parse(data)
    assert [frame_bytes(p) for p in parse(data, cuts)] == [frame_bytes(p) for p in whole]
    for p in whole:
        assert p.footer in FOOTERS and len(p.aux) == 6 and p.counts.shape == (8,)
        assert np.all(p.counts >= -(2**23)) and np.all(p.counts < 2**23)


@given(s=streams(garbage=st.nothing()), cuts=st.lists(st.integers(0, 1000), max_size=8))
def test_clean_stream_yields_every_packet(s, cuts):
    data, frames, _ = s
    assert [frame_bytes(p) for p in parse(data, cuts)] == expected(frames)


@given(s=streams(garbage=st.binary(min_size=1, max_size=80).filter(lambda g: HEADER not in g)))
def test_garbage_without_a_header_byte_loses_no_packet(s):
    data, frames, _ = s
    assert [frame_bytes(p) for p in parse(data)] == expected(frames)


@given(s=streams())
def test_every_intact_packet_after_garbage_is_still_yielded(s):
    """Garbage of any bytes between packets: each intact packet is yielded, in order.

    A false frame may be taken out of the garbage itself (the format has no
    checksum) but the intact packets all come out, in their order.
    """
    data, frames, dirty = s
    got = [frame_bytes(p) for p in parse(data)]
    want = expected(frames)
    it = iter(got)
    missing = [w for w in want if not any(g == w for g in it)]
    assert not missing, f"{len(missing)} of {len(want)} intact packets lost; garbage before packets {dirty}"


@given(counters=st.lists(st.integers(0, 255), min_size=1, max_size=60))
def test_sequencer_indices_increase_and_gaps_add_up(counters):
    seq = _Sequencer()
    rows = []
    for c in counters:
        rows += seq.push(_pk(c))
    rows += seq.flush()
    assert len(rows) == len(counters)
    indices = [r[0] for r in rows]
    assert all(b > a for a, b in zip(indices, indices[1:]))
    assert indices[-1] + 1 == len(rows) + sum(r[2] for r in rows)


def _pk(counter):
    p = PacketParser()
    return p.feed(packet(counter, bytes(30), 0xC0))[0]

"""Read a recording into arrays, also when the writing process was killed.

The reader walks the file's records from the start instead of trusting the
summary at the end, so a file whose tail is missing (SIGKILL) or damaged reads
up to the last whole, CRC-valid chunk: ``truncated`` is then True and
``problems`` says what was wrong. ``mcap.reader.make_reader`` cannot read such
a file (it needs the footer); :func:`repair` turns it into one that it can.
"""

from __future__ import annotations

import json
import math
import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from hicdev.recording import schemas
from hicdev.recording.writer import (MAGIC, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_HEADER,
                                     OP_MESSAGE, OP_METADATA, OP_SCHEMA, McapWriter)

_KNOWN_OPS = frozenset(range(0x01, 0x10))
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")


# --------------------------------------------------------------------------
# record walk
# --------------------------------------------------------------------------

class _Sink:
    """What the walk reports to; subclasses keep what they need."""

    def schema(self, sid: int, name: str, encoding: str, data: bytes) -> None: ...
    def channel(self, cid: int, schema_id: int, topic: str, encoding: str, metadata: dict[str, str]) -> None: ...
    def message(self, cid: int, seq: int, log_time: int, publish_time: int, data: bytes) -> None: ...
    def metadata(self, name: str, values: dict[str, str]) -> None: ...
    def chunk_end(self) -> None: ...


class _Log:
    """Problems found on the walk; ``lost`` when some data could not be read."""

    def __init__(self) -> None:
        self.items: list[str] = []
        self.lost = False

    def add(self, text: str, lost: bool = True) -> None:
        self.items.append(text)
        self.lost = self.lost or lost


class _Cursor:
    """Reads MCAP primitives from a buffer; raises ValueError past the end."""

    def __init__(self, buf: Any, pos: int, end: int):
        self.buf, self.pos, self.end = buf, pos, end

    def take(self, n: int) -> bytes:
        if self.pos + n > self.end:
            raise ValueError("field runs past the end of its record")
        b = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return b

    def u(self, fmt: str) -> int:
        s = struct.calcsize(fmt)
        if self.pos + s > self.end:
            raise ValueError("field runs past the end of its record")
        (v,) = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += s
        return v

    def string(self) -> str:
        return self.take(self.u("<I")).decode()

    def str_map(self) -> dict[str, str]:
        stop = self.pos + self.u("<I")
        out = {}
        while self.pos < stop:
            k = self.string()
            out[k] = self.string()
        return out


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _walk_records(buf: Any, start: int, end: int, sink: _Sink, log: _Log, where: str) -> str:
    """Walk records in buf[start:end]; returns 'footer', 'data_end', 'end' or 'cut'."""
    pos = start
    while pos < end:
        if pos + 9 > end:
            log.add(f"{where}: record header cut off at offset {pos}")
            return "cut"
        op, length = _REC.unpack_from(buf, pos)
        body, stop = pos + 9, pos + 9 + length
        if stop > end:
            log.add(f"{where}: record 0x{op:02x} at offset {pos} is cut off ({end - body} of {length} bytes present)")
            return "cut"
        if op == OP_MESSAGE and length >= 22:  # the common case, kept free of calls and objects
            cid, seq, lt, pt = _MSG.unpack_from(buf, body)
            sink.message(cid, seq, lt, pt, bytes(buf[body + 22:stop]))
            pos = stop
            continue
        if op not in _KNOWN_OPS:
            log.add(f"{where}: unknown record opcode 0x{op:02x} at offset {pos} (damaged?); stopped there")
            return "cut"
        try:
            state = _one_record(op, buf, body, stop, sink, log, pos)
        except (ValueError, UnicodeDecodeError, struct.error) as exc:
            log.add(f"{where}: record 0x{op:02x} at offset {pos} is damaged: {exc}")
            if op == OP_CHUNK:
                pos = stop
                continue
            return "cut"
        if state:
            return state
        pos = stop
    return "end"


def _one_record(op: int, buf: Any, body: int, stop: int, sink: _Sink, log: _Log, pos: int) -> str | None:
    c = _Cursor(buf, body, stop)
    if op == OP_MESSAGE:
        if body + 22 > stop:
            raise ValueError("message record too short")
        cid, seq, lt, pt = _MSG.unpack_from(buf, body)
        sink.message(cid, seq, lt, pt, bytes(buf[body + 22:stop]))
    elif op == OP_CHUNK:
        _chunk(c, sink, log, pos)
    elif op == OP_SCHEMA:
        sid = c.u("<H")
        name, enc = c.string(), c.string()
        sink.schema(sid, name, enc, c.take(c.u("<I")))
    elif op == OP_CHANNEL:
        cid, sid = c.u("<H"), c.u("<H")
        topic, enc = c.string(), c.string()
        sink.channel(cid, sid, topic, enc, c.str_map())
    elif op == OP_METADATA:
        name = c.string()
        sink.metadata(name, c.str_map())
    elif op == OP_DATA_END:
        return "data_end"
    elif op == OP_FOOTER:
        return "footer"
    elif op == OP_HEADER:
        c.string(), c.string()
    # MESSAGE_INDEX, CHUNK_INDEX, ATTACHMENT(_INDEX), STATISTICS, SUMMARY_OFFSET: nothing to keep
    return None


def _chunk(c: _Cursor, sink: _Sink, log: _Log, pos: int) -> None:
    start, end, size, crc = _CHUNK_HEAD.unpack_from(c.buf, c.pos)
    c.pos += _CHUNK_HEAD.size
    compression = c.string()
    stored = c.take(c.u("<Q"))
    try:
        records = _decompress(compression, stored, size)
    except Exception as exc:  # the codec's own error type
        raise ValueError(f"chunk does not decompress ({compression}): {exc}") from None
    if len(records) != size or (crc and zlib.crc32(records) != crc):
        raise ValueError(f"chunk CRC or size mismatch (chunk of {start / 1e9:.3f}-{end / 1e9:.3f} s skipped)")
    state = _walk_records(records, 0, len(records), sink, log, f"chunk at offset {pos}")
    if state != "end":
        log.add(f"chunk at offset {pos}: unexpected {state} record inside a chunk")
    sink.chunk_end()


@dataclass
class _Walk:
    truncated: bool
    problems: list[str]


def _walk_file(path: str | Path, sink: _Sink) -> _Walk:
    log = _Log()
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        if size == 0:
            return _Walk(True, [f"{path}: empty file"])
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            head = bytes(buf[:8])
            if head != MAGIC[:len(head)]:
                raise ValueError(f"{path}: not an MCAP file (starts with {head!r})")
            if size < 8:
                return _Walk(True, [f"{path}: file ends inside the magic"])
            state = _walk_records(buf, 8, size, sink, log, str(path))
            if state == "data_end":
                _check_tail(buf, size, log, str(path))
            elif state == "end":
                log.add(f"{path}: ends without data-end record (writer did not finish)")
    # "footer" without data end is a valid (summary-less) file
    return _Walk(log.lost or state not in ("data_end", "footer"), log.items)


def _check_tail(buf: Any, size: int, log: _Log, where: str) -> None:
    """Footer and magic present and the summary CRC right; the data is complete either way."""
    foot = size - 8 - 29
    if foot < 0 or bytes(buf[size - 8:]) != MAGIC or buf[foot] != OP_FOOTER:
        log.add(f"{where}: footer or closing magic damaged (data section complete)", lost=False)
        return
    _, _, summary_start, offsets_start, crc = struct.unpack_from("<BQQQI", buf, foot)
    if crc and summary_start and summary_start <= foot:
        if zlib.crc32(bytes(buf[foot:foot + 25]), zlib.crc32(bytes(buf[summary_start:foot]))) != crc:
            log.add(f"{where}: summary section CRC mismatch (data section complete)", lost=False)


# --------------------------------------------------------------------------
# the Recording
# --------------------------------------------------------------------------

@dataclass
class Frames:
    """Raw CAN frames in bus order: times (s), IDs, payload bytes (n, width) + length, direction."""

    t: np.ndarray  # float64, s of control time
    id: np.ndarray  # uint32
    data: np.ndarray  # (n, width) uint8, zero-padded; width >= 8
    dlc: np.ndarray  # uint8 payload length
    rx: np.ndarray  # bool: received by the controller (False: sent by it)

    def __len__(self) -> int:
        return len(self.t)

    def payload(self, i: int) -> bytes:
        return bytes(self.data[i, :self.dlc[i]])

    def tuples(self) -> Iterator[tuple[float, int, bytes, bool]]:
        """(t, arb_id, data, received) per frame, the tap's own signature."""
        for i in range(len(self.t)):
            yield float(self.t[i]), int(self.id[i]), self.payload(i), bool(self.rx[i])

    def of_id(self, arb_id: int) -> "Frames":
        m = self.id == arb_id
        return Frames(self.t[m], self.id[m], self.data[m], self.dlc[m], self.rx[m])

    @classmethod
    def empty(cls) -> "Frames":
        return cls(np.zeros(0), np.zeros(0, np.uint32), np.zeros((0, 8), np.uint8), np.zeros(0, np.uint8),
                   np.zeros(0, bool))


@dataclass
class Recording:
    path: str
    metadata: dict[str, dict[str, str]]
    frames: Frames
    channels: dict[str, dict[str, np.ndarray]]  # topic -> field -> array, plus "t" (s)
    units: dict[str, dict[str, str]]
    descriptions: dict[str, str]
    events: list[dict[str, Any]]  # each with "t" (s) and "kind"
    truncated: bool
    problems: list[str] = field(default_factory=list)
    message_counts: dict[str, int] = field(default_factory=dict)
    start: float = 0.0
    end: float = 0.0

    @property
    def duration(self) -> float:
        return self.end - self.start


class _Collect(_Sink):
    def __init__(self) -> None:
        self.channels: dict[int, tuple[str, str, dict[str, str]]] = {}
        self.times: dict[int, list[int]] = {}
        self.payloads: dict[int, list[bytes]] = {}
        self.meta: dict[str, dict[str, str]] = {}
        self.orphans = 0

    def channel(self, cid, schema_id, topic, encoding, metadata):
        self.channels[cid] = (topic, encoding, metadata)
        self.times.setdefault(cid, [])
        self.payloads.setdefault(cid, [])

    def message(self, cid, seq, log_time, publish_time, data):
        times = self.times.get(cid)
        if times is None:
            self.orphans += 1
            return
        times.append(log_time)
        self.payloads[cid].append(data)

    def metadata(self, name, values):
        self.meta.setdefault(name, {}).update(values)


def _loads_all(payloads: list[bytes], topic: str, problems: list[str]) -> list[Any]:
    if not payloads:
        return []
    try:
        return json.loads(b"[" + b",".join(payloads) + b"]")
    except ValueError:
        out = []
        for i, p in enumerate(payloads):
            try:
                out.append(json.loads(p))
            except ValueError as exc:
                problems.append(f"{topic}: message {i} is not valid JSON ({exc}); dropped")
                out.append(None)
        return out


def _column(values: list[Any], unit: str) -> np.ndarray:
    if unit:
        return np.array([math.nan if v is None else v for v in values], dtype=np.float64)
    kinds = set(map(type, values))
    if kinds <= {int}:
        return np.array(values, dtype=np.int64)
    if kinds <= {int, float, type(None)}:
        return np.array([math.nan if v is None else v for v in values], dtype=np.float64)
    return np.array(values, dtype=object)


def _decode_frames(batches: list[Any], problems: list[str]) -> Frames:
    t_ns: list[int] = []
    ids: list[int] = []
    hexes: list[str] = []
    rx: list[bool] = []
    for b in batches:
        if not isinstance(b, dict):
            continue
        try:
            n = len(b["t_ns"])
            if not (len(b["id"]) == len(b["data"]) == len(b["rx"]) == n):
                raise ValueError("arrays of different lengths")
        except (KeyError, TypeError, ValueError) as exc:
            problems.append(f"{schemas.FRAMES_TOPIC}: batch not in the documented form ({exc}); dropped")
            continue
        t_ns += b["t_ns"]
        ids += b["id"]
        hexes += b["data"]
        rx += b["rx"]
    if not t_ns:
        return Frames.empty()
    dlc = np.fromiter(map(len, hexes), dtype=np.int64, count=len(hexes)) // 2
    width = max(8, int(dlc.max()))
    data = np.frombuffer(bytes.fromhex("".join(h.ljust(2 * width, "0") for h in hexes)),
                         dtype=np.uint8).reshape(len(hexes), width)
    return Frames(np.array(t_ns, dtype=np.int64) / 1e9, np.array(ids, dtype=np.uint32), data,
                  dlc.astype(np.uint8), np.array(rx, dtype=bool))


def read_recording(path: str | Path) -> Recording:
    """Read every topic into arrays; never raises for a truncated or damaged tail."""
    sink = _Collect()
    walk = _walk_file(path, sink)
    problems = walk.problems
    if sink.orphans:
        problems.append(f"{sink.orphans} messages on channels whose definition was not found; dropped")
    frames = Frames.empty()
    channels: dict[str, dict[str, np.ndarray]] = {}
    units: dict[str, dict[str, str]] = {}
    descriptions: dict[str, str] = {}
    events: list[dict[str, Any]] = []
    counts: dict[str, int] = {}
    starts, ends = [], []
    for cid, (topic, encoding, md) in sink.channels.items():
        times = sink.times[cid]
        counts[topic] = len(times)
        if times:
            starts.append(min(times))
            ends.append(max(times))
        if encoding != "json":
            problems.append(f"{topic}: message encoding {encoding!r} is not decoded")
            continue
        kind = md.get(schemas.META_KIND, "")
        if kind not in ("frames", "events") and topic not in (schemas.FRAMES_TOPIC, schemas.EVENTS_TOPIC):
            channels[topic], units[topic] = decode_channel(topic, md, times, sink.payloads[cid], problems)
            descriptions[topic] = md.get(schemas.META_DESCRIPTION, "")
            continue
        decoded = _loads_all(sink.payloads[cid], topic, problems)
        if kind == "frames" or topic == schemas.FRAMES_TOPIC:
            frames = _decode_frames(decoded, problems)
            if len(frames):
                ends.append(int(round(float(frames.t.max()) * 1e9)))
        elif kind == "events" or topic == schemas.EVENTS_TOPIC:
            for lt, ev in zip(times, decoded):
                if isinstance(ev, dict):
                    events.append({"t": lt / 1e9, "kind": ev.pop("kind", ""), **ev})
    events.sort(key=lambda e: e["t"])
    start = min(starts) / 1e9 if starts else 0.0
    end = max(ends) / 1e9 if ends else 0.0
    return Recording(str(path), sink.meta, frames, channels, units, descriptions, events, walk.truncated,
                     problems, counts, start, end)


_QUOTE, _COLON, _OPEN, _CLOSE, _COMMA, _SPACE = (ord(c) for c in '":{}, ')


def _numeric_rows(payloads: list[bytes], fields: list[str]) -> np.ndarray | None:
    """All payloads as an (n, fields) float array, if every value is a number (else None).

    hicdev writes ``{"f1":v1,"f2":v2,...}`` in field order, so dropping the
    keys and braces leaves a comma-separated list of numbers for numpy to
    parse in one call: about 10x faster than json.loads and a dict per sample.
    The first and last samples are checked against json.loads, so a payload
    with its keys in another order (or a string value) takes the slow path.
    """
    if not payloads or not fields:
        return None
    # Blank out keys (everything between quotes, the quotes and the colon),
    # braces and commas, vectorised; what is left is "v1 v2 ..." for numpy's
    # C parser. A string value is blanked too, so the count check below fails.
    buf = np.frombuffer(b",".join(payloads).replace(b"null", b"nan "), dtype=np.uint8).copy()
    quote = buf == _QUOTE
    inside = (np.cumsum(quote, dtype=np.uint8) & 1).view(bool)  # parity of quotes so far
    blank = inside | quote | (buf == _COLON) | (buf == _OPEN) | (buf == _CLOSE) | (buf == _COMMA)
    buf[blank] = _SPACE
    flat = np.fromstring(buf.tobytes(), dtype=np.float64, sep=" ")  # stops at the first non-number
    if flat.size != len(payloads) * len(fields):
        return None
    rows = flat.reshape(len(payloads), len(fields))
    for i in (0, len(payloads) - 1):
        try:
            ref = json.loads(payloads[i])
            want = [math.nan if ref.get(f) is None else float(ref[f]) for f in fields]
        except (ValueError, TypeError, KeyError, AttributeError):
            return None
        if list(ref) != fields or not np.array_equal(rows[i], want, equal_nan=True):
            return None
    return rows


def decode_channel(topic: str, md: dict[str, str], times: list[int], payloads: list[bytes],
                   problems: list[str]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """A channel's payloads as columns: the numeric fast path when it applies, else JSON."""
    if schemas.META_FIELDS in md:
        fields = json.loads(md[schemas.META_FIELDS])
        units = json.loads(md.get(schemas.META_UNITS, "{}"))
        rows = _numeric_rows(payloads, fields)
        if rows is not None:
            t = np.array(times, dtype=np.int64)
            cols = {"t": t / 1e9}
            for j, f in enumerate(fields):
                col = rows[:, j]
                if not units.get(f) and np.all(np.isfinite(col)) and np.all(col == np.round(col)):
                    col = col.astype(np.int64)  # state fields that hold integers (statuswords)
                cols[f] = col
            if np.any(np.diff(t) < 0):
                order = np.argsort(t, kind="stable")
                cols = {k: v[order] for k, v in cols.items()}
            return cols, {f: units.get(f, "") for f in fields}
    return _decode_channel(topic, md, times, _loads_all(payloads, topic, problems))


def _decode_channel(topic: str, md: dict[str, str], times: list[int], decoded: list[Any]
                    ) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    keep = [i for i, d in enumerate(decoded) if isinstance(d, dict)]
    rows = [decoded[i] for i in keep]
    t = np.array([times[i] for i in keep], dtype=np.int64)
    if schemas.META_FIELDS in md:
        fields = json.loads(md[schemas.META_FIELDS])
        units = json.loads(md.get(schemas.META_UNITS, "{}"))
    else:  # a foreign JSON channel: fields in first-seen order, no units
        fields = list(dict.fromkeys(k for r in rows for k in r))
        units = {}
    order = np.argsort(t, kind="stable") if np.any(np.diff(t) < 0) else None
    cols = {"t": t / 1e9}
    for f in fields:
        cols[f] = _column([r.get(f) for r in rows], units.get(f, ""))
    if order is not None:
        cols = {k: v[order] for k, v in cols.items()}
    return cols, {f: units.get(f, "") for f in fields}


# --------------------------------------------------------------------------
# repair
# --------------------------------------------------------------------------

class _Copy(_Sink):
    def __init__(self, writer: McapWriter):
        self.w = writer
        self.schema_ids: dict[int, int] = {0: 0}
        self.channel_ids: dict[int, int] = {}
        self.count = 0
        self.dropped = 0

    def schema(self, sid, name, encoding, data):
        if sid not in self.schema_ids:
            self.schema_ids[sid] = self.w.add_schema(name, encoding, data)

    def channel(self, cid, schema_id, topic, encoding, metadata):
        if cid not in self.channel_ids:
            self.channel_ids[cid] = self.w.add_channel(topic, encoding, self.schema_ids.get(schema_id, 0), metadata)

    def message(self, cid, seq, log_time, publish_time, data):
        new = self.channel_ids.get(cid)
        if new is None:
            self.dropped += 1
            return
        self.w.add_messages(new, [log_time], [data], seq, [publish_time])
        self.count += 1

    def metadata(self, name, values):
        self.w.add_metadata(name, values)

    def chunk_end(self):
        self.w.flush()


def repair(path: str | Path, out_path: str | Path) -> int:
    """Copy every readable message of ``path`` into a valid, indexed file; returns the message count."""
    if Path(path).resolve() == Path(out_path).resolve():
        raise ValueError(f"repair: out_path must differ from the input ({path})")
    with open(out_path, "wb") as f:
        w = McapWriter(f)
        sink = _Copy(w)
        walk = _walk_file(path, sink)
        if walk.problems or sink.dropped:
            w.add_metadata("repair", {"problems": "\n".join(walk.problems),
                                      "dropped_messages": str(sink.dropped)})
        w.finish()
    return sink.count

"""MCAP files at the record level: chunk CRCs written and verified, damage found and read around.

rosbags' MCAP writer leaves every chunk's ``uncompressed_crc`` at 0 ("not computed"), so a flipped
byte in a bag written by it is found only when a message fails to deserialise, or never (a flipped
float). ``ChecksummedWriter`` is rosbags' ``Writer`` whose MCAP storage fills the CRC in; every bag
the project writes goes through it (``bags.BagWriter``, the ROS recorder).

``scan_mcap`` walks one file record by record (the ``mcap`` stream reader for the top level, a
plain parser for the records inside a chunk) and reports what cannot be read as ``Damage``:

- ``chunk``: a chunk whose decompressed records fail the CRC, do not decompress, or do not parse;
  its messages are skipped, the others are read. Its log-time span comes from the chunk header and
  its lost messages per topic from the message index records that follow it;
- ``truncated``: the file ends (or its records stop making sense, e.g. a damaged record length)
  before the data section does: everything from ``offset`` on is lost; what it held is unknown,
  except that it was logged after ``start_ns`` (the last readable log time);
- ``summary``: the same after the data section ended: the index is lost, no message is;
- ``messages``: messages of a channel whose channel record was lost with a damaged chunk.

A chunk written with CRC 0 (by another tool, or before this module) cannot be verified; the walk
still checks that its records parse, and counts it in ``McapScan.unchecked``. No ROS import here.
"""

from __future__ import annotations

import functools
import os
import struct
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

__all__ = [
    "DAMAGE_KINDS",
    "Damage",
    "McapScan",
    "scan_mcap",
    "rosbag2_writer",
]

DAMAGE_KINDS = ("chunk", "truncated", "summary", "messages")
_CHUNK_CRC_OFFSET = 1 + 8 + 8 + 8 + 8  # opcode, record length, message start/end time, uncompressed size
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_DATA_END = 0x07, 0x0F
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


@dataclass(frozen=True)
class Damage:
    """A part of a bag that cannot be read: where it is, what it held (as far as is known), and why.

    ``file``: the MCAP file; ``kind``: one of ``DAMAGE_KINDS`` (module docstring); ``detail``: why
    (the CRC values, the decoder's error); ``offset``: byte offset of the damaged chunk record or
    of the first unreadable byte; ``chunk``: the chunk's number in the file (0-based, ``chunk``
    only); ``start_ns``/``end_ns``: the log-time span of what was lost (None: unknown);
    ``messages``: topic -> messages lost (None: unknown).
    """

    file: str
    kind: str
    detail: str
    offset: int | None = None
    chunk: int | None = None
    start_ns: int | None = None
    end_ns: int | None = None
    messages: dict[str, int] | None = None

    def __post_init__(self) -> None:
        if self.kind not in DAMAGE_KINDS:
            raise ValueError(f"Damage.kind must be one of {DAMAGE_KINDS}, got {self.kind!r}")

    @property
    def loses_data(self) -> bool:
        """Whether messages were lost (every kind but ``summary``, which loses only the index)."""
        return self.kind != "summary"

    @property
    def lost_messages(self) -> int | None:
        """Messages lost in all (None: unknown)."""
        return None if self.messages is None else sum(self.messages.values())

    def as_dict(self) -> dict[str, Any]:
        return {"file": self.file, "kind": self.kind, "chunk": self.chunk, "offset": self.offset,
                "start_ns": self.start_ns, "end_ns": self.end_ns,
                "messages": None if self.messages is None else dict(self.messages), "detail": self.detail}

    def describe(self) -> str:
        """One line: which file, which part, what was lost, why."""
        def s(ns: int) -> str:
            return f"{ns / 1e9:.3f} s"

        if self.messages is None:
            lost = "an unknown number of messages"
        else:
            lost = ", ".join(f"{n} {topic}" for topic, n in sorted(self.messages.items())) or "no message"
            lost += " messages" if self.messages else ""
        if self.kind == "chunk":
            span = f", log time {s(self.start_ns)} .. {s(self.end_ns)}" if self.start_ns is not None else ""
            return (f"bag file {self.file}: chunk {self.chunk} (at byte {self.offset}{span}) is damaged "
                    f"({self.detail}); lost {lost}")
        if self.kind == "truncated":
            after = f" logged after {s(self.start_ns)}" if self.start_ns is not None else ""
            return (f"bag file {self.file}: truncated or damaged from byte {self.offset} on ({self.detail}); "
                    f"lost {lost}{after}")
        if self.kind == "summary":
            return (f"bag file {self.file}: summary section damaged from byte {self.offset} on ({self.detail}); "
                    f"every message was read")
        return f"bag file {self.file}: {self.detail}; lost {lost}"


@dataclass
class McapScan:
    """What ``scan_mcap`` found in one file.

    ``size`` bytes; ``chunks`` chunk records read (damaged ones included), ``unchecked`` of them
    without a CRC; ``complete``: the footer was reached; ``damage``; ``topics``: topic -> schema
    name and ``counts``: topic -> readable messages (both filled only by a decoding scan).
    """

    file: str
    size: int = 0
    chunks: int = 0
    unchecked: int = 0
    complete: bool = False
    damage: list[Damage] = field(default_factory=list)
    topics: dict[str, str] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def intact(self) -> bool:
        """Nothing lost and the file whole (footer read)."""
        return self.complete and not self.damage


# --- reading ----------------------------------------------------------------------------------------


def _string(data: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(data, pos)
    end = pos + 4 + n
    if end > len(data):
        raise ValueError(f"a string at byte {pos} runs past its record")
    return bytes(data[pos + 4:end]).decode(), end


def _records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """``(opcode, body start, body end)`` of the records packed in ``data`` (a chunk's content)."""
    pos, n = 0, len(data)
    while pos < n:
        if pos + 9 > n:
            raise ValueError(f"a record header at byte {pos} of the chunk is cut off")
        op = data[pos]
        (length,) = _U64.unpack_from(data, pos + 1)
        body, end = pos + 9, pos + 9 + length
        if end > n:
            raise ValueError(f"a record of {length} bytes at byte {pos} of the chunk runs past its end")
        yield op, body, end
        pos = end


def _decompress(chunk) -> bytes:
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    else:
        raise ValueError(f"unsupported compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"decompressed to {len(data)} bytes, the header says {chunk.uncompressed_size}")
    return data


class _Walk:
    """One pass over one file (``scan_mcap``); channel ids are per file."""

    def __init__(self, file: Path, decode: bool, on_message: Callable[[str, int, bytes], None] | None,
                 topics: set[str] | None):
        self.file, self.decode, self.on_message, self.want = file, decode, on_message, topics
        self.scan = McapScan(str(file))
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, str] = {}    # id -> topic
        self.types: dict[int, str] = {}       # id -> schema name
        self.pending: list[dict] = []         # damaged chunks, their message index counts by channel id
        self.orphans: dict[int, list[int]] = defaultdict(list)  # channel id -> log times, channel unknown
        self.last_ns: int | None = None
        self.index_target: dict | None = None  # the damaged chunk that the next message indexes describe

    # ------------------------------------------------------------------ records

    def _schema(self, sid: int, name: str) -> None:
        self.schemas[sid] = name

    def _channel(self, cid: int, sid: int, topic: str) -> None:
        self.channels[cid] = topic
        self.types[cid] = self.schemas.get(sid, self.types.get(cid, "?"))

    def _message(self, cid: int, t: int, data) -> None:
        self.last_ns = t if self.last_ns is None else max(self.last_ns, t)
        topic = self.channels.get(cid)
        if topic is None:
            self.orphans[cid].append(t)
            return
        self.scan.counts[topic] = self.scan.counts.get(topic, 0) + 1
        if self.on_message is not None and (self.want is None or topic in self.want):
            self.on_message(topic, t, bytes(data))

    def _parse_chunk(self, data: bytes) -> list[tuple]:
        """The chunk's schema, channel and message records, all parsed before any is used."""
        out = []
        for op, body, end in _records(data):
            if op == _OP_MESSAGE:
                if end - body < 22:
                    raise ValueError(f"a message record of {end - body} bytes is shorter than its header")
                (cid,) = _U16.unpack_from(data, body)
                (t,) = _U64.unpack_from(data, body + 6)
                out.append((_OP_MESSAGE, cid, t, memoryview(data)[body + 22:end]))
            elif op == _OP_CHANNEL:
                cid, sid = _U16.unpack_from(data, body)[0], _U16.unpack_from(data, body + 2)[0]
                topic, _ = _string(data, body + 4)
                out.append((_OP_CHANNEL, cid, sid, topic))
            elif op == _OP_SCHEMA:
                (sid,) = _U16.unpack_from(data, body)
                name, _ = _string(data, body + 2)
                out.append((_OP_SCHEMA, sid, name))
        return out

    def _chunk(self, chunk, offset: int) -> None:
        number = self.scan.chunks
        self.scan.chunks += 1
        if chunk.uncompressed_crc == 0:
            self.scan.unchecked += 1
        try:
            data = _decompress(chunk)
            if chunk.uncompressed_crc != 0:
                crc = zlib.crc32(data)
                if crc != chunk.uncompressed_crc:
                    raise ValueError(f"CRC mismatch: the header says {chunk.uncompressed_crc:#010x}, "
                                     f"the data has {crc:#010x}")
            # Only a decoding pass needs the records; a chunk without CRC is parsed anyway, as its check.
            records = self._parse_chunk(data) if self.decode or chunk.uncompressed_crc == 0 else []
        except Exception as exc:  # noqa: BLE001 - any failure to decode the chunk damages it, and only it
            self.pending.append({"chunk": number, "offset": offset, "start_ns": int(chunk.message_start_time),
                                 "end_ns": int(chunk.message_end_time), "detail": _reason(exc), "index": {}})
            return
        if not self.decode:
            t = int(chunk.message_end_time)
            self.last_ns = t if self.last_ns is None else max(self.last_ns, t)
            return
        for rec in records:
            if rec[0] == _OP_MESSAGE:
                self._message(rec[1], rec[2], rec[3])
            elif rec[0] == _OP_CHANNEL:
                self._channel(rec[1], rec[2], rec[3])
            else:
                self._schema(rec[1], rec[2])

    # ------------------------------------------------------------------ the file

    def _summary(self) -> None:
        """Schemas and channels from the summary section, when the file has a readable one (so that
        the messages after a damaged first chunk still have their channel)."""
        from mcap.reader import SeekingReader

        try:
            with open(self.file, "rb") as f:
                summary = SeekingReader(f).get_summary()
        except Exception:  # noqa: BLE001 - no footer or no summary: the data section alone tells
            return
        if summary is None:
            return
        for s in summary.schemas.values():
            self._schema(s.id, s.name)
        for c in summary.channels.values():
            self._channel(c.id, c.schema_id, c.topic)

    def run(self) -> McapScan:
        from mcap.records import Channel, Chunk, DataEnd, Footer, Message, MessageIndex, Schema
        from mcap.stream_reader import StreamReader

        scan = self.scan
        scan.size = self.file.stat().st_size
        self._summary()
        data_end = False
        with open(self.file, "rb") as f:
            start = 0
            records = StreamReader(f, emit_chunks=True).records
            try:
                for record in records:
                    end = f.tell()
                    if isinstance(record, Chunk):
                        damaged = len(self.pending)
                        self._chunk(record, start)
                        # The message indexes after a damaged chunk count its lost messages.
                        self.index_target = self.pending[-1] if len(self.pending) > damaged else None
                    elif isinstance(record, MessageIndex):
                        if self.index_target is not None:
                            self.index_target["index"][record.channel_id] = len(record.records)
                    elif isinstance(record, Schema):
                        self._schema(record.id, record.name)
                    elif isinstance(record, Channel):
                        self._channel(record.id, record.schema_id, record.topic)
                    elif isinstance(record, Message):
                        self._message(record.channel_id, int(record.log_time), record.data)
                    elif isinstance(record, DataEnd):
                        data_end = True
                    elif isinstance(record, Footer):
                        scan.complete = True
                    start = end
            except Exception as exc:  # noqa: BLE001 - the stream is unreadable from `start` on
                kind = "summary" if data_end else "truncated"
                if type(exc).__name__ == "InvalidMagic" and start == 0:
                    detail = "not an MCAP file: its first bytes are not the MCAP magic"
                elif start == scan.size:
                    detail = "the file ends after a whole record, without its summary and footer"
                elif f.tell() >= scan.size:
                    detail = f"the file ends inside a record ({scan.size - start} bytes of it)"
                else:
                    detail = _reason(exc)
                scan.damage.append(Damage(str(self.file), kind, detail, offset=start,
                                          start_ns=self.last_ns if kind == "truncated" else None))
        scan.damage[:0] = [self._chunk_damage(p) for p in self.pending]
        if self.orphans:
            lost = {f"channel {cid}": len(ts) for cid, ts in sorted(self.orphans.items())}
            times = [t for ts in self.orphans.values() for t in ts]
            scan.damage.append(Damage(str(self.file), "messages",
                                      f"{sum(lost.values())} messages of channels whose channel record was lost",
                                      start_ns=min(times), end_ns=max(times), messages=lost))
        scan.topics = {self.channels[c]: self.types.get(c, "?") for c in sorted(self.channels)}
        return scan

    def _chunk_damage(self, p: dict) -> Damage:
        messages: dict[str, int] | None = None
        if p["index"]:
            messages = {}
            for cid, n in sorted(p["index"].items()):
                topic = self.channels.get(cid, f"channel {cid}")
                messages[topic] = messages.get(topic, 0) + n
        return Damage(str(self.file), "chunk", p["detail"], offset=p["offset"], chunk=p["chunk"],
                      start_ns=p["start_ns"], end_ns=p["end_ns"], messages=messages)


def _reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text if type(exc) is ValueError else f"{type(exc).__name__}: {text}"


def scan_mcap(path: str | os.PathLike, *, decode: bool = False,
              on_message: Callable[[str, int, bytes], None] | None = None,
              topics: set[str] | None = None) -> McapScan:
    """Walk one MCAP file and return what was found (module docstring).

    ``decode=False`` only decompresses each chunk and checks its CRC (about as fast as reading the
    file). ``decode=True`` also parses every intact chunk's records: it fills ``McapScan.topics``
    and ``counts`` and calls ``on_message(topic, log_time_ns, cdr_bytes)`` for every readable
    message (of ``topics`` only, if given), in file order. Never raises for damage; ``OSError``
    if the file cannot be opened.
    """
    return _Walk(Path(path), decode or on_message is not None, on_message, topics).run()


# --- writing ----------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _writer_class():
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin
    from rosbags.rosbag2.storage_mcap import McapWriter

    class ChecksummedMcapStorage(McapWriter):
        """rosbags' MCAP storage writer, with each chunk's CRC32 of its uncompressed records filled in
        (the chunk record is written by rosbags, then its CRC field is overwritten in place)."""

        def close_chunk(self) -> None:
            with self.chunk.bio.getbuffer() as view:
                crc = zlib.crc32(view)
            start = self.bio.tell()
            super().close_chunk()
            end = self.bio.tell()
            self.bio.seek(start + _CHUNK_CRC_OFFSET)
            self.bio.write(_U32.pack(crc))
            self.bio.seek(end)

    class ChecksummedWriter(Writer):
        """rosbags' rosbag2 ``Writer`` whose MCAP files carry chunk CRCs."""

        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: ChecksummedMcapStorage}

    return ChecksummedWriter


def rosbag2_writer(path: str | os.PathLike):
    """A rosbags rosbag2 ``Writer`` (latest version, MCAP storage) for the new bag directory ``path``,
    whose chunks carry their CRC (module docstring); not yet opened."""
    cls = _writer_class()
    return cls(Path(path), version=cls.VERSION_LATEST, storage_plugin=_mcap_plugin())


def _mcap_plugin():
    from rosbags.rosbag2.enums import StoragePlugin

    return StoragePlugin.MCAP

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
still checks that its records parse, and counts it in ``McapScan.unchecked``.

Splitting: ``ChecksummedWriter.split()`` closes the bag's current MCAP file (summary and index
written, so it is complete on its own) and continues the same bag in the next file, as rosbag2's
``--max-bag-size`` / ``--max-bag-duration`` do: ``<bag>/<bag>.mcap``, ``<bag>/<bag>_1.mcap``, ... .
The bag's one ``metadata.yaml`` lists every file under ``relative_file_paths`` and ``files`` (each
with its start, duration and message count, the fields rosbag2 writes), so ``ros2 bag info``,
``ros2 bag play`` and rosbags' ``AnyReader`` read the split files as one bag. ``metadata.yaml`` is
rewritten at every split too (listing the files closed so far): after a crash, the closed files
stay a readable bag and only the open file is lost from it. No ROS import here.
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
    "BagFile",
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
            span = (f", log time {s(self.start_ns)} .. {s(self.end_ns)}"  # type: ignore[arg-type]  # set together
                    if self.start_ns is not None else "")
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
        out: list[tuple] = []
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
    from rosbags.interfaces import ConnectionExtRosbag2
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionMode, StoragePlugin
    from rosbags.rosbag2.errors import WriterError
    from rosbags.rosbag2.metadata import dump_qos_v8, dump_qos_v9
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
        """rosbags' rosbag2 ``Writer`` whose MCAP files carry chunk CRCs, and which can ``split()`` the
        bag into several MCAP files (module docstring). Without a split it writes exactly what rosbags'
        ``Writer`` writes."""

        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: ChecksummedMcapStorage}

        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.closed_files: list[BagFile] = []  # the files split off so far, in order
            self._files: list[Path] = []
            self._file_stats = _FileStats()

        @property
        def files(self) -> list[Path]:
            """Every MCAP file of the bag so far, in order (while open, the one being written last)."""
            return list(self._files)

        def open(self) -> None:
            super().open()
            assert self.storage is not None  # open() made it
            self._files = [Path(self.storage.path)] if self.storage_plugin == StoragePlugin.MCAP else []

        def write(self, connection, timestamp: int, data) -> None:
            super().write(connection, timestamp, data)
            self._file_stats.add(int(timestamp))

        def split(self) -> Path:
            """Close the current MCAP file and continue the bag in a new one; returns the new file."""
            if self.storage is None:
                raise WriterError(f"bag {self.path}: cannot split a bag that is not open")
            if self.storage_plugin != StoragePlugin.MCAP or self.compression_mode == CompressionMode.FILE:
                raise WriterError(f"bag {self.path}: only an MCAP bag without file compression can split")
            storage = self.storage
            self.closed_files.append(self._file_stats.record(Path(storage.path).name))
            self._file_stats = _FileStats()
            storage.close(self.version, self._metadata_text())
            # a _FileTarget for the Path: the storage only joins its file name onto it
            target = _FileTarget(self.path, f"{self.path.name}_{len(self.closed_files)}")
            self.storage = ChecksummedMcapStorage(target, self.compression_mode)  # type: ignore[arg-type]
            seen: set[str] = set()
            dump_qos = dump_qos_v9 if self.version >= 9 else dump_qos_v8
            for conn in self.connections:  # the same schemas and channel ids in every file
                if conn.msgtype not in seen:
                    seen.add(conn.msgtype)
                    self.storage.add_msgtype(conn)
                # a rosbag2 writer's connections have rosbag2 extensions
                qos = conn.ext.offered_qos_profiles  # type: ignore[union-attr]
                self.storage.add_connection(conn, _qos_text(dump_qos(list(qos))))
            self._write_metadata(self._metadata(self.closed_files))  # the closed files: a bag if we crash now
            self._files.append(Path(self.storage.path))
            return self._files[-1]

        def close(self) -> None:
            if not self.closed_files:
                super().close()
                return
            assert self.storage is not None
            self.closed_files.append(self._file_stats.record(Path(self.storage.path).name))
            self.storage.close(self.version, self._metadata_text())
            self.storage = None
            self._write_metadata(self._metadata(self.closed_files))

        # -- metadata.yaml, as rosbags' Writer.close writes it, with every file listed

        def _metadata(self, files: list[BagFile]) -> dict:
            dump_qos = dump_qos_v9 if self.version >= 9 else dump_qos_v8
            written = [f for f in files if f.message_count]
            start = min((f.start_ns for f in written), default=self.min_timestamp)
            end = max((f.start_ns + f.duration_ns for f in written), default=start)
            compression_format = self.compression_format if self.compression_mode == CompressionMode.MESSAGE else ""
            return {"rosbag2_bagfile_information": {
                "version": self.version,
                "storage_identifier": self.storage_plugin.name.lower(),
                "relative_file_paths": [f.path for f in files],
                "duration": {"nanoseconds": max(0, end - start)},
                "starting_time": {"nanoseconds_since_epoch": start},
                "message_count": sum(f.message_count for f in files),
                "topics_with_message_count": [
                    {"topic_metadata": {"name": c.topic, "type": c.msgtype,
                                        "serialization_format": c.ext.serialization_format,
                                        "offered_qos_profiles": dump_qos(list(c.ext.offered_qos_profiles)),
                                        "type_description_hash": c.digest},
                     "message_count": self.counts[c.id]}
                    for c in self.connections if isinstance(c.ext, ConnectionExtRosbag2)],
                "compression_format": compression_format,
                "compression_mode": "message" if self.compression_mode == CompressionMode.MESSAGE else "",
                "files": [{"path": f.path, "starting_time": {"nanoseconds_since_epoch": f.start_ns},
                           "duration": {"nanoseconds": f.duration_ns}, "message_count": f.message_count}
                          for f in files],
                "custom_data": self.custom_data or None,
                "ros_distro": "rosbags",
            }}

        def _metadata_text(self) -> str:
            """The metadata as an MCAP file's own ``rosbag2`` metadata record holds it (the files so far)."""
            return _yaml_text(self._metadata(self.closed_files)["rosbag2_bagfile_information"]).strip()

        def _write_metadata(self, metadata: dict) -> None:
            tmp = self.metapath.with_suffix(".yaml.tmp")
            tmp.write_text(_yaml_text(metadata), "utf8")
            tmp.replace(self.metapath)

    return ChecksummedWriter


@dataclass(frozen=True)
class BagFile:
    """One MCAP file of a bag, as rosbag2's ``metadata.yaml`` lists it under ``files``: the path relative
    to the bag directory, the first message's log time, the span to the last, and the messages in it."""

    path: str
    start_ns: int
    duration_ns: int
    message_count: int


class _FileStats:
    """Log-time span and message count of the file being written."""

    def __init__(self) -> None:
        self.first: int | None = None
        self.last: int | None = None
        self.count = 0

    def add(self, t_ns: int) -> None:
        self.first = t_ns if self.first is None else min(self.first, t_ns)
        self.last = t_ns if self.last is None else max(self.last, t_ns)
        self.count += 1

    def record(self, name: str) -> BagFile:
        if self.first is None or self.last is None:  # both set by the first add
            return BagFile(name, 0, 0, 0)
        return BagFile(name, self.first, self.last - self.first, self.count)


class _FileTarget:
    """What rosbags' MCAP storage is given instead of the bag directory so that it writes the file
    ``<directory>/<stem>.mcap``: it only builds ``path / f"{path.name}.mcap"`` from it."""

    def __init__(self, directory: Path, stem: str) -> None:
        self.directory, self.name = Path(directory), stem

    def __truediv__(self, other: str) -> Path:
        return self.directory / other


def _qos_text(dumped) -> str:
    return dumped if isinstance(dumped, str) else _yaml_text(dumped).strip()


def _yaml_text(data) -> str:
    import yaml

    return yaml.safe_dump(data, default_flow_style=False, sort_keys=True)


def rosbag2_writer(path: str | os.PathLike):
    """A rosbags rosbag2 ``Writer`` (latest version, MCAP storage) for the new bag directory ``path``,
    whose chunks carry their CRC and which can ``split()`` (module docstring); not yet opened."""
    cls = _writer_class()
    return cls(Path(path), version=cls.VERSION_LATEST, storage_plugin=_mcap_plugin())


def _mcap_plugin():
    from rosbags.rosbag2.enums import StoragePlugin

    return StoragePlugin.MCAP

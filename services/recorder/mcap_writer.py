"""MCAP recording of a run: chunked, compressed, indexed, and written as it happens.

Messages collect in an open chunk (zstd-compressed when it closes). A chunk closes before it
would exceed :data:`CHUNK_BYTES` of message data, or once its oldest message is
:data:`CHUNK_SECONDS` old (wall clock; a background thread checks every :data:`TICK_S`), and a
closed chunk goes to the file at once with its message indexes. On :meth:`Recorder.close` the
summary follows: schemas, channels, statistics, chunk and metadata indexes, so indexed readers
(the TypeScript ``McapIndexedReader`` that Foxglove seeks with, ``mcap info``) read every message.

After a crash (``kill -9``) the file has no summary, but every closed chunk is whole: everything
recorded up to ``CHUNK_SECONDS + TICK_S`` before the kill is readable by the streaming reader
(:func:`read_messages`) and :func:`services.recorder.inspect.recover` rewrites it as an indexed
file (``cdc recording recover IN OUT``).

Public channels (a contract other tools read) are documented in README.md (## Recording) and
written by ``services.runner.recording.WorldChannels``; ``/bus/...`` holds raw wire messages in
service mode.
"""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any, Iterator

from mcap.writer import CompressionType, Writer

JSON_SCHEMA = json.dumps({"type": "object"}).encode()

CHUNK_BYTES = 1 << 20  # a chunk's uncompressed message data stays below 1 MiB (one bigger message aside)
CHUNK_SECONDS = 0.5  # ... and it closes once its oldest message is this old
TICK_S = 0.1  # how often the background thread looks at the open chunk's age
_MESSAGE_OVERHEAD = 40  # bytes of a message record besides its data (opcode, length, ids, times)
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class RecordingError(ValueError):
    """A file that is missing or not an MCAP recording; the message starts with the path."""


class Recorder:
    """Thread-safe: writers and the chunk-closing thread share one lock."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, *, compression: str = "zstd",
                 chunk_bytes: int = CHUNK_BYTES, chunk_seconds: float = CHUNK_SECONDS,
                 profile: str = "cdc-mapf", library: str = "cdc-mapf", nice: int = 0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        # The writer's own size rule is a backstop; this class closes chunks before they pass
        # chunk_bytes (see write_raw).
        self._w = Writer(self._f, compression=COMPRESSION[compression], use_chunking=True,
                         chunk_size=4 * chunk_bytes)
        self._w.start(profile=profile, library=library)
        self._lock = threading.Lock()
        self._chunk_bytes = chunk_bytes
        self._chunk_seconds = chunk_seconds
        self._pending_bytes = 0  # records in the open chunk
        self._pending_msgs = 0
        self._oldest = 0.0  # monotonic time of the open chunk's first message
        if metadata:
            self._w.add_metadata("run", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.closed = False
        self._w.flush()  # header and metadata are on disk before the first message
        self._nice = nice
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick_loop, name="mcap-chunks", daemon=True)
        self._ticker.start()

    # ------------------------------------------------------------------ writing
    def schema(self, name: str, encoding: str, data: bytes) -> int:
        with self._lock:
            return self._schema(name, encoding, data)

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get((name, encoding))
        if sid is None:
            sid = self._w.register_schema(name, encoding, data)
            self._schemas[(name, encoding)] = sid
            self._pending_bytes += len(data) + len(name) + 32
        return sid

    def channel(self, topic: str, encoding: str, schema_id: int | None = None) -> int:
        """Register ``topic`` (once); ``schema_id`` None: a JSON channel gets the generic
        ``{"type": "object"}`` JSON Schema, any other encoding none."""
        with self._lock:
            return self._channel(topic, encoding, schema_id)

    def _channel(self, topic: str, encoding: str, schema_id: int | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if schema_id is None:
                schema_id = self._schema("json", "jsonschema", JSON_SCHEMA) if encoding == "json" else 0
            cid = self._w.register_channel(topic, encoding, schema_id)
            self._channels[topic] = cid
            self._seq[topic] = 0
            self._pending_bytes += len(topic) + len(encoding) + 32
        return cid

    def write_json(self, topic: str, obj: Any, log_time_ns: int | None = None) -> None:
        self.write_raw(topic, json.dumps(obj, separators=(",", ":")).encode(), "json", log_time_ns)

    def write_raw(self, topic: str, data: bytes, encoding: str = "msgpack", log_time_ns: int | None = None,
                  publish_time_ns: int | None = None) -> None:
        now = time.time_ns() if log_time_ns is None else log_time_ns
        size = len(data) + len(topic) + _MESSAGE_OVERHEAD
        with self._lock:
            if self.closed:
                raise ValueError(f"{self.path}: the recording is closed")
            cid = self._channel(topic, encoding)
            if self._pending_msgs and self._pending_bytes + size > self._chunk_bytes:
                self._close_chunk()
            self._seq[topic] += 1
            self._w.add_message(cid, now, data, publish_time_ns if publish_time_ns is not None else now,
                                self._seq[topic])
            if not self._pending_msgs:
                self._oldest = time.monotonic()
            self._pending_msgs += 1
            self._pending_bytes += size

    def _close_chunk(self) -> None:
        self._w.flush()  # finalizes the open chunk, writes it and its message indexes, flushes the file
        self._pending_bytes = self._pending_msgs = 0

    def flush(self) -> None:
        """Close the open chunk now (it is readable after a crash from here on)."""
        with self._lock:
            if not self.closed and self._pending_msgs:
                self._close_chunk()

    def _tick_loop(self) -> None:
        if self._nice:
            try:  # this thread only (compression runs here when a chunk closes by age)
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self._nice)
            except (OSError, AttributeError):
                pass
        while not self._stop.wait(TICK_S):
            with self._lock:
                if (not self.closed and self._pending_msgs
                        and time.monotonic() - self._oldest >= self._chunk_seconds):
                    self._close_chunk()

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """One more MCAP metadata record (before :meth:`close`)."""
        with self._lock:
            self._w.add_metadata(name, {k: str(v) for k, v in values.items()})

    def close(self) -> None:
        """Close the last chunk and write the summary (statistics, indexes) and the footer."""
        self._stop.set()
        if threading.current_thread() is not self._ticker:
            self._ticker.join(timeout=5)
        with self._lock:
            if not self.closed:
                self._w.finish()
                self._f.close()
                self.closed = True

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- reading
def open_recording(path: str | Path):
    """An open binary file of an existing MCAP recording, or :class:`RecordingError`."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file")
    if p.is_dir():
        raise RecordingError(f"{p}: is a directory, not an MCAP file")
    f = open(p, "rb")
    head = f.read(8)
    f.seek(0)
    if head != b"\x89MCAP0\r\n":
        f.close()
        raise RecordingError(f"{p}: not an MCAP file" + (" (empty)" if not head else " (no MCAP magic)"))
    return f


def iter_records(f) -> Iterator[Any]:
    """Every record in file order, chunk contents unpacked; stops quietly where a crash cut the file."""
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader

    try:
        yield from StreamReader(f, skip_magic=False).records
    except EndOfFile:  # a truncated trailing record after a crash ends the stream
        return


def read_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) for every message, in file order; works on unfinished files."""
    from mcap.records import Channel, Message

    channels: dict[int, str] = {}
    with open_recording(path) as f:
        for rec in iter_records(f):
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
            elif isinstance(rec, Message):
                topic = channels.get(rec.channel_id, "?")
                if topics is None or topic in topics:
                    yield topic, rec.log_time, rec.data


def read_json(path: str | Path, topic: str) -> list[Any]:
    return [json.loads(d) for _, _, d in read_messages(path, [topic])]

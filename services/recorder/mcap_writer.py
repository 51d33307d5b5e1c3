"""MCAP recording of a run, written as it happens.

Chunking is off and the file is flushed after every message batch, so a crash loses nothing
already recorded: an unfinished file (no footer) is still read by ``mcap``'s streaming reader
(:func:`read_messages` below falls back to it).

Public channels (a contract other tools read): ``/world/map`` once, ``/world/state`` once per
step, ``/world/events`` once per step; ``/mac/grants`` and ``/mac/outcomes`` per step when a
channel is modelled; ``/bus/...`` for raw wire messages in service mode.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Iterator

from mcap.writer import CompressionType, Writer

JSON_SCHEMA = json.dumps({"type": "object"}).encode()


class Recorder:
    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, compression=CompressionType.NONE, use_chunking=False)
        self._w.start(profile="cdc-mapf", library="cdc-mapf")
        if metadata:
            self._w.add_metadata("run", {k: str(v) for k, v in metadata.items()})
        self._json_schema = self._w.register_schema("json", "jsonschema", JSON_SCHEMA)
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.closed = False

    def _channel(self, topic: str, encoding: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = self._json_schema if encoding == "json" else 0
            cid = self._w.register_channel(topic, encoding, schema)
            self._channels[topic] = cid
            self._seq[topic] = 0
        return cid

    def write_json(self, topic: str, obj: Any, log_time_ns: int | None = None) -> None:
        self.write_raw(topic, json.dumps(obj, separators=(",", ":")).encode(), "json", log_time_ns)

    def write_raw(self, topic: str, data: bytes, encoding: str = "msgpack", log_time_ns: int | None = None,
                  publish_time_ns: int | None = None) -> None:
        cid = self._channel(topic, encoding)
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._seq[topic] += 1
        self._w.add_message(cid, now, data, publish_time_ns if publish_time_ns is not None else now, self._seq[topic])

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self.closed:
            self._w.finish()
            self._f.close()
            self.closed = True

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) for every message, in file order; works on unfinished files."""
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message

    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id, "?")
                    if topics is None or topic in topics:
                        yield topic, rec.log_time, rec.data
        except Exception as e:  # a truncated trailing record after a crash ends the stream
            if "EndOfFile" in type(e).__name__ or isinstance(e, (EOFError, ValueError)):
                return
            raise


def read_json(path: str | Path, topic: str) -> list[Any]:
    return [json.loads(d) for _, _, d in read_messages(path, [topic])]

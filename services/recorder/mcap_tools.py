"""What ``cdc recording info|cat|recover`` do, on any MCAP file (like ``mcap info``/``cat``/``recover``).

- :func:`info`: header, channels with their message counts, duration, chunks and compression, and
  the index status: ``indexed`` (summary with statistics, chunk and message indexes: what
  indexed readers such as Foxglove's need), ``unindexed`` (a finished file without chunk
  indexes: indexed readers see no message) or ``unfinished`` (no summary: the writer was killed).
- :func:`messages`: every message (in log-time order through the index when the file has one,
  else in file order).
- :func:`recover`: rewrite whatever a file holds up to where it was cut as a new chunked,
  indexed file (same header, schemas, channels, messages, metadata, attachments).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

from mcap.writer import Writer

from services.recorder.mcap_writer import CHUNK_BYTES, COMPRESSION, RecordingError, iter_records, open_recording


def _summary(f):
    """(header, summary) from the file's footer and summary section, or None if it has none."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        r = make_reader(f)
        return r.get_header(), r.get_summary()
    except (McapError, EOFError, ValueError, IndexError, KeyError):  # no footer / summary: an unfinished file
        return None
    finally:
        f.seek(0)


def info(path: str | Path) -> dict:
    """A description of the file (see the module docstring); raises :class:`RecordingError`."""
    from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema

    p = Path(path)
    with open_recording(p) as f:
        got = _summary(f)
        out: dict[str, Any] = {"path": str(p), "bytes": p.stat().st_size}
        if got is not None and got[1] is not None:
            header, s = got
            st = s.statistics
            counts = dict(st.channel_message_counts) if st is not None else {}
            out.update(profile=header.profile, library=header.library)
            if st is not None and s.chunk_indexes and (st.message_count == 0 or any(
                    ci.message_index_offsets for ci in s.chunk_indexes)):
                out["index"] = "indexed"
            else:
                out["index"] = "unindexed"
            schemas = {sid: sc for sid, sc in s.schemas.items()}
            channels = [_channel_row(ch, schemas.get(ch.schema_id), counts.get(cid, 0))
                        for cid, ch in sorted(s.channels.items())]
            comp = sorted({ci.compression or "none" for ci in s.chunk_indexes})
            out["chunks"] = {"count": len(s.chunk_indexes), "compression": comp,
                             "compressed_bytes": sum(ci.compressed_size for ci in s.chunk_indexes),
                             "uncompressed_bytes": sum(ci.uncompressed_size for ci in s.chunk_indexes)}
            out["statistics"] = st is not None
            messages = st.message_count if st is not None else sum(counts.values())
            start, end = (st.message_start_time, st.message_end_time) if st is not None else (0, 0)
            out["metadata"] = sorted({mi.name for mi in s.metadata_indexes})
            out["attachments"] = len(s.attachment_indexes)
        else:  # no summary: count by reading the whole stream
            out["index"] = "unfinished"
            schemas, chans, counts = {}, {}, {}
            start = end = None
            messages = 0
            metadata: set[str] = set()
            out["profile"] = out["library"] = ""
            for rec in iter_records(f):
                if isinstance(rec, Message):
                    messages += 1
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                    start = rec.log_time if start is None else min(start, rec.log_time)
                    end = rec.log_time if end is None else max(end, rec.log_time)
                elif isinstance(rec, Channel):
                    chans[rec.id] = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Header):
                    out.update(profile=rec.profile, library=rec.library)
                elif isinstance(rec, Metadata):
                    metadata.add(rec.name)
            channels = [_channel_row(ch, schemas.get(ch.schema_id), counts.get(cid, 0))
                        for cid, ch in sorted(chans.items())]
            f.seek(0)
            from mcap.stream_reader import StreamReader

            n_chunks = 0
            try:
                for rec in StreamReader(f, emit_chunks=True).records:
                    n_chunks += isinstance(rec, Chunk)
            except Exception:  # cut where the crash cut it
                pass
            out["chunks"] = {"count": n_chunks}
            out["statistics"] = False
            out["metadata"] = sorted(metadata)
            start, end = start or 0, end or 0
        out["messages"] = int(messages)
        out["start_ns"], out["end_ns"] = int(start), int(end)
        out["duration_s"] = round((end - start) / 1e9, 6) if messages else 0.0
        out["channels"] = channels
    return out


def _channel_row(ch, schema, count: int) -> dict:
    return {"id": ch.id, "topic": ch.topic, "encoding": ch.message_encoding,
            "schema": schema.name if schema is not None else "", "messages": int(count)}


def format_info(d: dict) -> str:
    idx = {"indexed": "indexed (summary, statistics, chunk and message indexes)",
           "unindexed": "NOT indexed: no chunk/message indexes, indexed readers see no messages "
                        "(cdc recording recover IN OUT)",
           "unfinished": "NOT indexed: unfinished file (no summary; the writer did not close it): "
                         "cdc recording recover IN OUT"}[d["index"]]
    ch = d.get("chunks", {})
    lines = [f"path:        {d['path']} ({d['bytes']:,} bytes)",
             f"library:     {d.get('library', '')}",
             f"profile:     {d.get('profile', '')}",
             f"index:       {idx}",
             f"messages:    {d['messages']:,}",
             f"duration:    {d['duration_s']:.3f} s",
             f"chunks:      {ch.get('count', 0)}" + (f" ({', '.join(ch['compression'])}; "
                                                    f"{ch['compressed_bytes']:,} of {ch['uncompressed_bytes']:,} bytes)"
                                                    if ch.get("compression") else ""),
             f"metadata:    {', '.join(d.get('metadata', [])) or '-'}",
             f"channels:    {len(d['channels'])}"]
    w = max([len(c["topic"]) for c in d["channels"]] + [5])
    for c in d["channels"]:
        schema = f"  [{c['schema']}]" if c["schema"] else ""
        lines.append(f"  ({c['id']:>2}) {c['topic']:<{w}}  {c['messages']:>8,} msgs  {c['encoding']}{schema}")
    return "\n".join(lines)


def messages(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, encoding, log_time_ns, data) of every message (optionally of ``topics`` only)."""
    from mcap.records import Channel, Message

    with open_recording(path) as f:
        got = _summary(f)
        if got is not None and got[1] is not None and got[1].chunk_indexes:
            from mcap.reader import make_reader

            for _, ch, m in make_reader(f).iter_messages(topics=topics, log_time_order=True):
                yield ch.topic, ch.message_encoding, m.log_time, m.data
            return
        chans: dict[int, Channel] = {}
        for rec in iter_records(f):
            if isinstance(rec, Channel):
                chans[rec.id] = rec
            elif isinstance(rec, Message):
                ch = chans.get(rec.channel_id)
                if ch is not None and (topics is None or ch.topic in topics):
                    yield ch.topic, ch.message_encoding, rec.log_time, rec.data


def recover(src: str | Path, dst: str | Path, compression: str = "zstd") -> dict:
    """Rewrite ``src`` (possibly cut by a crash) as a chunked, indexed MCAP file at ``dst``."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

    src, dst = Path(src), Path(dst)
    if dst.exists() and src.exists() and dst.resolve() == src.resolve():
        raise RecordingError(f"{dst}: the output must be a different file from the input")
    counts = {"messages": 0, "channels": 0, "schemas": 0, "metadata": 0, "attachments": 0}
    with open_recording(src) as f:
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(dst.name + ".part")
        with open(tmp, "wb") as out:
            w = Writer(out, compression=COMPRESSION[compression], use_chunking=True, chunk_size=CHUNK_BYTES)
            started = False
            schema_ids: dict[int, int] = {0: 0}
            channel_ids: dict[int, int] = {}
            for rec in iter_records(f):
                if isinstance(rec, Header):
                    if not started:
                        w.start(profile=rec.profile, library=rec.library)
                        started = True
                    continue
                if not started:
                    w.start()
                    started = True
                if isinstance(rec, Schema):
                    if rec.id not in schema_ids:
                        schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                        counts["schemas"] += 1
                elif isinstance(rec, Channel):
                    if rec.id not in channel_ids:
                        channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                                 schema_ids.get(rec.schema_id, 0), rec.metadata)
                        counts["channels"] += 1
                elif isinstance(rec, Message):
                    cid = channel_ids.get(rec.channel_id)
                    if cid is not None:  # a message always follows its channel in a file we wrote
                        w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                        counts["messages"] += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                    counts["metadata"] += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                    counts["attachments"] += 1
            if not started:
                w.start()
            w.finish()
        tmp.replace(dst)
    counts["output"] = str(dst)
    return counts

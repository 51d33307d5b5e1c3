"""``cdc recording``: inspect, repair and animate MCAP recordings (ours or any MCAP file).

- ``cdc recording info PATH [--json]``: channels, message counts, duration, chunks, index status;
- ``cdc recording cat PATH [--topics T,...] [--limit N] [--json]``: the messages, one per line
  (JSON payloads as they are, the bus's msgpack decoded to JSON);
- ``cdc recording recover IN OUT``: rewrite a file cut by a crash (or an unindexed one) as a
  chunked, indexed file;
- ``cdc recording render IN OUT.(gif|mp4|svg) [--fps F] [--max-frames N]``: an animation of the run.
"""
from __future__ import annotations

import json
import sys

from services.api import recording_messages
from services.recorder import mcap_tools
from services.recorder.mcap_writer import RecordingError


def register(sub) -> None:
    p = sub.add_parser("recording", help="inspect, recover and render MCAP recordings")
    rs = p.add_subparsers(dest="recording_command", metavar="SUBCOMMAND")
    rs.required = True

    q = rs.add_parser("info", help="channels, message counts, duration, index status (like `mcap info`)")
    q.add_argument("path", metavar="PATH")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=cmd_info)

    q = rs.add_parser("cat", help="print the messages, one per line (like `mcap cat`)")
    q.add_argument("path", metavar="PATH")
    q.add_argument("--topics", default=None, help="comma-separated topics (default: all)")
    q.add_argument("--limit", type=int, default=None, metavar="N", help="stop after N messages")
    q.add_argument("--json", action="store_true",
                   help='one JSON object per line: {"topic", "log_time_ns", "encoding", "data"}')
    q.set_defaults(func=cmd_cat)

    q = rs.add_parser("recover", help="rewrite a file cut by a crash as a chunked, indexed MCAP file")
    q.add_argument("src", metavar="IN")
    q.add_argument("dst", metavar="OUT")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_recover)

    q = rs.add_parser("render", help="an animation of the run: OUT.gif, OUT.mp4 (needs ffmpeg) or OUT.svg")
    q.add_argument("src", metavar="IN")
    q.add_argument("dst", metavar="OUT")
    q.add_argument("--fps", type=float, default=None, help="frames per second (default 1 / T_pkt, at most 30)")
    q.add_argument("--max-frames", type=int, default=None, metavar="N", help="only the first N frames")
    q.set_defaults(func=cmd_render)


def cmd_info(args) -> int:
    d = mcap_tools.info(args.path)
    print(json.dumps(d) if args.json else mcap_tools.format_info(d))
    return 0


def cmd_cat(args) -> int:
    if args.limit is not None and args.limit < 0:
        raise RecordingError(f"--limit: must be >= 0, got {args.limit}")
    topics = [t for t in args.topics.split(",") if t] if args.topics else None
    out = sys.stdout
    n = 0
    try:
        for topic, enc, ns, payload in recording_messages(args.path, topics):
            if args.limit is not None and n >= args.limit:
                break
            if args.json:
                out.write(json.dumps({"topic": topic, "log_time_ns": ns, "encoding": enc, "data": payload},
                                     separators=(",", ":")) + "\n")
            else:
                out.write(f"{ns / 1e9:.9f} {topic} [{enc}] {json.dumps(payload, separators=(',', ':'))}\n")
            n += 1
    except BrokenPipeError:  # `cdc recording cat ... | head`
        sys.stderr.close()
        return 0
    return 0


def cmd_recover(args) -> int:
    d = mcap_tools.recover(args.src, args.dst)
    if args.json:
        print(json.dumps(d))
    else:
        print(f"recovered {d['messages']:,} messages on {d['channels']} channels into {d['output']} (indexed)")
    return 0


def cmd_render(args) -> int:
    from services.recorder import render

    if args.fps is not None and not (args.fps > 0):
        raise RecordingError(f"--fps: must be positive, got {args.fps}")
    if args.max_frames is not None and args.max_frames < 1:
        raise RecordingError(f"--max-frames: must be >= 1, got {args.max_frames}")
    render.check_output(args.dst)  # before reading anything
    d = render.render(args.src, args.dst, fps=args.fps, max_frames=args.max_frames)
    print(f"{d['output']}: {d['frames']} frames ({d['format']})")
    return 0

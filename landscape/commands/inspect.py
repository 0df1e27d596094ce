"""`landscape inspect` and `landscape recover`: look at and repair recordings."""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import numpy as np

from telemetry.recording import RecordingWarning, open_recording
from telemetry.recovery import recover_recording


def add_inspect(sub: argparse._SubParsersAction):
    p = sub.add_parser("inspect", help="print a recording's topics, counts, steps, episodes, config and size")
    p.add_argument("run", help="an rl-landscape .mcap recording")
    return run_inspect


def run_inspect(args: argparse.Namespace) -> int:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RecordingWarning)
        rec = open_recording(args.run)
    with rec:
        chunks = rec.verify()
        counts = rec.message_counts()
        size = rec.path.stat().st_size
        print(f"recording  {rec.path}  ({size / 1e6:.2f} MB, {chunks} chunks, format v{rec.format_version})")
        print(f"run id     {rec.run_id}")
        print(f"seed       {rec.seed}")
        print(f"created    {rec.metadata.get('created', '')}   git {rec.metadata.get('git_commit') or '-'}")
        print("topics")
        for topic, info in sorted(rec.topics.items()):
            print(f"  {topic:<28} {counts.get(topic, 0):>9} msgs  {info['schema']}")
        for stream in rec.step_streams:
            s = _stream_summary(rec, stream)
            if s is None:
                print(f"stream {stream}: empty")
                continue
            fields = ", ".join(f.name + (f"[{f.width}]" if f.shape else "") for f in rec.step_streams[stream])
            print(
                f"stream {stream}: steps {s['step'][0]}..{s['step'][1]}, "
                f"episodes {s['episode'][0]}..{s['episode'][1]} ({s['episodes']} seen), "
                f"wall time {s['wall_time'][1] - s['wall_time'][0]:.1f} s"
            )
            print(f"  fields: {fields}")
        for name, dim in rec.vector_streams.items():
            print(f"vector {name}: {counts.get('/vectors/' + name, 0)} records of {dim} float32")
        print(f"attachments {', '.join(rec.attachment_names) or '-'}")
        events = rec.events()
        if events:
            print("events")
            for e in events:
                print(f"  step {e['step']} (episode {e['episode']}): {e['kind']}: {e['message']}")
        print("config")
        print("  " + json.dumps(rec.config, indent=2, sort_keys=True).replace("\n", "\n  "))
    for w in caught:
        print(
            f"landscape inspect: warning: {w.message}; `landscape recover` writes a complete copy",
            file=sys.stderr,
        )
    return 2 if caught else 0


def _stream_summary(rec, stream: str) -> dict | None:
    """The (min, max) of a step stream's step, episode and wall time and its number of distinct
    episodes, read chunk by chunk (None: no records)."""
    bounds: dict = {}
    episodes: set[int] = set()
    for chunk in rec.iter_scalars(stream, ("step", "episode", "wall_time")):
        if not len(chunk["step"]):
            continue
        for name, values in chunk.items():
            low, high = bounds.get(name, (values.min(), values.max()))
            bounds[name] = (min(low, values.min()), max(high, values.max()))
        episodes.update(np.unique(chunk["episode"]).tolist())
    return {**bounds, "episodes": len(episodes)} if bounds else None


def add_recover(sub: argparse._SubParsersAction):
    p = sub.add_parser("recover", help="write a valid MCAP from the readable part of a broken recording")
    p.add_argument("broken", help="the damaged or unfinished .mcap")
    p.add_argument("-o", "--output", required=True, help="where to write the recovered .mcap")
    p.add_argument("--force", action="store_true", help="replace OUTPUT if it exists")
    return run_recover


def run_recover(args: argparse.Namespace) -> int:
    report = recover_recording(args.broken, args.output, overwrite=args.force)
    print(
        f"wrote {args.output}: {report.messages} messages from {report.chunks_kept} chunks; "
        f"dropped {report.chunks_dropped} damaged chunks and {report.bytes_lost} unreadable trailing bytes"
    )
    with open_recording(args.output) as rec:  # prove the result reads cleanly
        rec.verify()
    return 0

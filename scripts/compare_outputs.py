"""Are two output folders the same run? Compares, file by file, what two versions of the code wrote
for the same command: every MCAP message's payload bytes (read with the third-party ``mcap`` reader,
CRCs checked) with its one wall-clock field (``wall_time``, protobuf field 4 of every message) taken
out, every metadata record and attachment, every ``.npz`` array to the bit, every ``.md`` and
``.json`` as text. What differs between any two runs by design is left out: the messages' log times
(wall clock), the run's ``created``, ``run_id`` and ``git_commit``. ``.rrd`` files are left out (the
Rerun SDK stamps its own times and ids).

    python scripts/compare_outputs.py OLD_DIR NEW_DIR [--ignore-config-keys a,b] [--ignore-lines RE]

``--ignore-config-keys``: fields of the recorded ``config.agent`` left out (fields one version has
and the other dropped); ``--ignore-lines``: lines of the text files matching this regular expression
left out (e.g. a report's timings); ``--rename OLD=NEW`` (repeatable): a name written differently by
design (e.g. a sweep configuration's hash), replaced in OLD_DIR's metadata, attachments and text
before comparing. Exit status 0 when everything else is equal, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

#: Metadata that differs between any two runs of the same command.
PER_RUN = ("created", "run_id", "git_commit")
#: The protobuf field number of every message's wall-clock time.
WALL_TIME_FIELD = 4


def _strip(config: str | bytes, ignore: set[str]) -> str:
    data = json.loads(config)
    for key in ignore:
        data.get("agent", {}).pop(key, None)
    return json.dumps(data, sort_keys=True)


def _varint(data: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[i]
        value |= (byte & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if byte < 0x80:
            return value, i


def without_wall_time(data: bytes) -> bytes:
    """A protobuf message's bytes without its top-level field :data:`WALL_TIME_FIELD`."""
    out, i = bytearray(), 0
    while i < len(data):
        start = i
        tag, i = _varint(data, i)
        wire = tag & 7
        if wire == 0:
            _, i = _varint(data, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            length, i = _varint(data, i)
            i += length
        else:
            raise ValueError(f"unexpected protobuf wire type {wire}")
        if tag >> 3 != WALL_TIME_FIELD:
            out += data[start:i]
    return bytes(out)


def _renamed(value, renames: dict[str, str]):
    for old, new in renames.items():
        value = (
            value.replace(old, new) if isinstance(value, str) else value.replace(old.encode(), new.encode())
        )
    return value


def mcap_contents(path: Path, ignore: set[str], renames: dict[str, str]) -> dict:
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        messages: dict[str, list] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            messages.setdefault(channel.topic, []).append(without_wall_time(message.data))
        metadata = {}
        for record in reader.iter_metadata():
            values = {k: _renamed(v, renames) for k, v in record.metadata.items() if k not in PER_RUN}
            if "config" in values:
                values["config"] = _strip(values["config"], ignore)
            metadata[record.name] = values
        attachments = {
            a.name: _strip(_renamed(a.data, renames), ignore) if a.name == "config.json" else a.data
            for a in reader.iter_attachments()
        }
    return {"messages": messages, "metadata": metadata, "attachments": attachments}


def compare_mcap(old: Path, new: Path, ignore: set[str], renames: dict[str, str]) -> list[str]:
    a, b = mcap_contents(old, ignore, renames), mcap_contents(new, ignore, {})
    out = []
    if set(a["messages"]) != set(b["messages"]):
        out.append(f"topics differ: {sorted(set(a['messages']) ^ set(b['messages']))}")
    for topic in sorted(set(a["messages"]) & set(b["messages"])):
        ma, mb = a["messages"][topic], b["messages"][topic]
        if ma != mb:
            first = next((i for i, (x, y) in enumerate(zip(ma, mb)) if x != y), min(len(ma), len(mb)))
            out.append(f"{topic}: {len(ma)} vs {len(mb)} messages, first difference at message {first}")
    for name in sorted(set(a["metadata"]) | set(b["metadata"])):
        va, vb = a["metadata"].get(name), b["metadata"].get(name)
        if va != vb:
            keys = sorted(k for k in set(va or {}) | set(vb or {}) if (va or {}).get(k) != (vb or {}).get(k))
            out.append(f"metadata {name}: differs in {keys}")
    names = set(a["attachments"]) | set(b["attachments"])
    if differ := sorted(n for n in names if a["attachments"].get(n) != b["attachments"].get(n)):
        out.append(f"attachments differ: {differ}")
    return out


def compare_npz(old: Path, new: Path, renames: dict[str, str]) -> list[str]:
    with np.load(old, allow_pickle=False) as a, np.load(new, allow_pickle=False) as b:
        if set(a.files) != set(b.files):
            return [f"keys differ: {sorted(set(a.files) ^ set(b.files))}"]
        out = []
        for key in a.files:
            x, y = a[key], b[key]
            if x.dtype.kind == "U" and renames:  # names, e.g. a run's label
                x = np.vectorize(lambda v: _renamed(v, renames), otypes=[y.dtype])(x) if x.size else x
            if x.dtype != y.dtype or x.tobytes() != y.tobytes():
                out.append(f"{key} differs")
        return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--ignore-config-keys", default="", help="comma-separated config.agent fields")
    parser.add_argument("--ignore-files", default="", help="comma-separated file names not compared")
    parser.add_argument("--ignore-lines", default=None, help="regular expression: text lines not compared")
    parser.add_argument("--rename", action="append", default=[], metavar="OLD=NEW", help="a name to map")
    args = parser.parse_args(argv)
    ignore = {k for k in args.ignore_config_keys.split(",") if k}
    skip = {k for k in args.ignore_files.split(",") if k}
    lines = re.compile(args.ignore_lines) if args.ignore_lines else None
    renames = dict(r.split("=", 1) for r in args.rename)
    files = sorted(
        p.relative_to(args.old)
        for p in args.old.rglob("*")
        if p.suffix in {".mcap", ".npz", ".md", ".json"} and p.name not in skip
    )
    newer = {
        p.relative_to(args.new) for p in args.new.rglob("*") if p.suffix in {".mcap", ".npz", ".md", ".json"}
    }
    counterpart = {rel: Path(_renamed(str(rel), renames)) for rel in files}
    problems = [
        f"only in {args.new}: {p}" for p in sorted(newer - set(counterpart.values())) if p.name not in skip
    ]
    for rel in files:
        old, new = args.old / rel, args.new / counterpart[rel]
        if not new.exists():
            problems.append(f"only in {args.old}: {rel}")
            continue
        if rel.suffix == ".mcap":
            found = compare_mcap(old, new, ignore, renames)
        elif rel.suffix == ".npz":
            found = compare_npz(old, new, renames)
        else:
            keep = [
                [line for line in text.splitlines() if not (lines and lines.search(line))]
                for text in (_renamed(old.read_text(), renames), new.read_text())
            ]
            found = [] if keep[0] == keep[1] else ["text differs"]
        problems += [f"{rel}: {p}" for p in found]
        print(f"{'same' if not found else 'DIFFERENT'}  {rel}")
    print("\n".join(problems) if problems else f"all {len(files)} files equal")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
